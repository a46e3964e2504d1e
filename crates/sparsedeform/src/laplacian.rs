//! The cotangent Laplacian and the lumped mass matrix of a triangle mesh.

use crate::mesh::p;
use crate::{Error, Result, TriMesh};
use faer::sparse::{SparseColMat, Triplet};

/// The cotangent Laplacian `L` (#V × #V), positive semi-definite:
/// `L_ij = −½ (cot α_ij + cot β_ij)` for an edge, `L_ii = −Σ_j L_ij`, so `L·1 = 0`
/// (Pinkall & Polthier 1993; the sign convention of libigl's `-cotmatrix`).
pub fn cotangent_laplacian(mesh: &TriMesh) -> Result<SparseColMat<usize, f64>> {
    let v = mesh.vertices();
    let mut trip = Vec::with_capacity(12 * mesh.n_faces());
    for t in mesh.faces() {
        for k in 0..3 {
            let (i, j, o) = (t[(k + 1) % 3], t[(k + 2) % 3], t[k]);
            let (a, b) = (p(v, i) - p(v, o), p(v, j) - p(v, o));
            let cross = a.cross(&b).norm();
            // A zero-area triangle has no cotangent; it contributes nothing rather than inf.
            let w = if cross > 0.0 { 0.5 * a.dot(&b) / cross } else { 0.0 };
            trip.push(Triplet::new(i, j, -w));
            trip.push(Triplet::new(j, i, -w));
            trip.push(Triplet::new(i, i, w));
            trip.push(Triplet::new(j, j, w));
        }
    }
    let n = mesh.n_vertices();
    SparseColMat::try_new_from_triplets(n, n, &trip).map_err(|e| Error::Numerical(format!("Laplacian assembly: {e:?}")))
}

/// The barycentric lumped mass matrix: a third of the area of each incident triangle, #V.
pub fn lumped_mass(mesh: &TriMesh) -> Vec<f64> {
    let mut m = vec![0.0; mesh.n_vertices()];
    for (t, a) in mesh.faces().iter().zip(mesh.face_areas()) {
        for &i in t {
            m[i] += a / 3.0;
        }
    }
    m
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::tests::octahedron;

    #[test]
    fn kills_constants_and_is_symmetric() {
        let m = octahedron();
        let l = cotangent_laplacian(&m).unwrap();
        let dense = l.to_dense();
        for i in 0..6 {
            let row: f64 = (0..6).map(|j| dense[(i, j)]).sum();
            assert!(row.abs() < 1e-12);
            for j in 0..6 {
                assert!((dense[(i, j)] - dense[(j, i)]).abs() < 1e-15);
            }
        }
        // Octahedron: equilateral faces, cot 60° = 1/√3, two faces per edge.
        assert!((dense[(0, 2)] + 1.0 / 3f64.sqrt()).abs() < 1e-12);
        let mass: f64 = lumped_mass(&m).iter().sum();
        assert!((mass - 4.0 * 3f64.sqrt()).abs() < 1e-12);
    }
}
