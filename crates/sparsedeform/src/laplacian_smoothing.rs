//! Implicit Laplacian smoothing (Desbrun et al. 1999): the "smooth" step of retiling a scan
//! into a low-res template (§5).
//!
//! Each step solves `(M + t L) x' = M x` with the cotangent Laplacian `L` and lumped mass `M`
//! of the input mesh (factorised once), `t = strength · h²` for the mean edge length `h`,
//! so one `strength` smooths a coarse or a fine mesh alike by about `√strength` edge
//! lengths a step. Unconditionally stable; like every Laplacian flow it shrinks a closed
//! surface slightly.

use crate::laplacian::{cotangent_laplacian, lumped_mass};
use crate::{Error, Result, TriMesh, Vec3};
use faer::linalg::solvers::SolveCore;
use faer::sparse::linalg::solvers::Llt;
use faer::sparse::{SparseColMat, Triplet};
use faer::{Conj, Mat, Side};

/// Smoothed vertex positions of `mesh`, #V: `steps` implicit steps of `strength > 0`.
/// Zero steps return the input.
pub fn laplacian_smoothing(mesh: &TriMesh, strength: f64, steps: usize) -> Result<Vec<Vec3>> {
    if !(strength.is_finite() && strength > 0.0) {
        return Err(Error::InvalidInput(format!("the smoothing strength must be positive, got {strength}")));
    }
    let mut x = mesh.vertices().to_vec();
    if steps == 0 {
        return Ok(x);
    }
    let n = mesh.n_vertices();
    let lap = cotangent_laplacian(mesh)?;
    let mass = lumped_mass(mesh);
    if let Some(i) = mass.iter().position(|&m| !(m > 0.0)) {
        return Err(Error::InvalidInput(format!("vertex {i} is in no triangle of positive area: it cannot be smoothed")));
    }
    let h = mesh.mean_edge_length();
    let t = strength * h * h;
    let mut trip: Vec<Triplet<usize, usize, f64>> = Vec::with_capacity(lap.compute_nnz() + n);
    for (j, &m) in mass.iter().enumerate() {
        for (i, val) in lap.row_idx_of_col(j).zip(lap.val_of_col(j)) {
            trip.push(Triplet::new(i, j, t * val));
        }
        trip.push(Triplet::new(j, j, m));
    }
    let a = SparseColMat::try_new_from_triplets(n, n, &trip).map_err(|e| Error::Numerical(format!("smoothing assembly: {e:?}")))?;
    let llt = Llt::try_new_with_symbolic(
        faer::sparse::linalg::solvers::SymbolicLlt::try_new(a.symbolic(), Side::Lower).map_err(|e| Error::Numerical(format!("symbolic Cholesky: {e:?}")))?,
        a.as_ref(),
        Side::Lower,
    )
    .map_err(|e| Error::Numerical(format!("Cholesky of the smoothing operator: {e:?}")))?;
    for _ in 0..steps {
        let mut rhs = Mat::<f64>::from_fn(n, 3, |i, c| mass[i] * x[i][c]);
        llt.solve_in_place_with_conj(Conj::No, rhs.as_mut());
        x = (0..n).map(|i| [rhs[(i, 0)], rhs[(i, 1)], rhs[(i, 2)]]).collect();
    }
    crate::mesh::validate_points("smoothed vertex", &x)?;
    Ok(x)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::tests::octahedron;
    use crate::template_fitting::tests::capsule;

    #[test]
    fn flattens_bumps_and_keeps_the_centroid() {
        let m = capsule(20, 16, 4.0, 0.5);
        // Bumps of ±0.05 on every other ring: smoothing must shrink them.
        let bumpy: Vec<Vec3> = m
            .vertices()
            .iter()
            .enumerate()
            .map(|(i, q)| {
                let ring = i / 16;
                let s = if i < 320 && ring % 2 == 0 { 1.1 } else { 1.0 };
                [q[0], s * q[1], s * q[2]]
            })
            .collect();
        let b = m.with_vertices(bumpy).unwrap();
        let out = laplacian_smoothing(&b, 0.5, 3).unwrap();
        let radius = |q: &Vec3| (q[1] * q[1] + q[2] * q[2]).sqrt();
        let spread = |v: &[Vec3]| {
            let r: Vec<f64> = (3 * 16..17 * 16).map(|i| radius(&v[i])).collect();
            r.iter().cloned().fold(f64::MIN, f64::max) - r.iter().cloned().fold(f64::MAX, f64::min)
        };
        assert!(spread(&out) < 0.3 * spread(b.vertices()), "{} vs {}", spread(&out), spread(b.vertices()));
        // The mass-weighted centroid is invariant: 1ᵀ M x' = 1ᵀ M x since 1ᵀ L = 0.
        let mass = lumped_mass(&b);
        for c in 0..3 {
            let before: f64 = b.vertices().iter().zip(&mass).map(|(q, w)| w * q[c]).sum();
            let after: f64 = out.iter().zip(&mass).map(|(q, w)| w * q[c]).sum();
            assert!((before - after).abs() < 1e-9, "{before} {after}");
        }
        assert_eq!(laplacian_smoothing(&octahedron(), 1.0, 0).unwrap(), octahedron().vertices().to_vec());
        assert!(laplacian_smoothing(&octahedron(), 0.0, 1).is_err());
    }
}
