//! Vertex normals of a triangle mesh.

use crate::mesh::p;
use crate::{TriMesh, Vec3};
use nalgebra::Vector3;

/// How face normals are weighted when summed at a vertex.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum NormalWeighting {
    /// By the triangle's area (the plain sum of cross products).
    Area,
    /// By the triangle's angle at the vertex (Thürmer & Wüthrich 1998): independent of
    /// how a region is tessellated, the default.
    #[default]
    Angle,
}

/// Unit vertex normals, #V; a vertex whose faces cancel out gets a zero normal.
pub fn vertex_normals(mesh: &TriMesh, weighting: NormalWeighting) -> Vec<Vec3> {
    vertex_normals_of(mesh.vertices(), mesh.faces(), weighting)
}

/// [`vertex_normals`] on raw arrays that the caller has already validated: `vertices` #V,
/// `faces` #T indexing them. Per-frame synthesis calls this with new positions.
pub fn vertex_normals_of(vertices: &[Vec3], faces: &[[usize; 3]], weighting: NormalWeighting) -> Vec<Vec3> {
    let mut acc = vec![Vector3::<f64>::zeros(); vertices.len()];
    for t in faces {
        let q = [p(vertices, t[0]), p(vertices, t[1]), p(vertices, t[2])];
        let cross = (q[1] - q[0]).cross(&(q[2] - q[0]));
        match weighting {
            NormalWeighting::Area => {
                for &i in t {
                    acc[i] += cross;
                }
            }
            NormalWeighting::Angle => {
                let len = cross.norm();
                if len == 0.0 {
                    continue;
                }
                let n = cross / len;
                for k in 0..3 {
                    let e1 = q[(k + 1) % 3] - q[k];
                    let e2 = q[(k + 2) % 3] - q[k];
                    acc[t[k]] += n * e1.angle(&e2);
                }
            }
        }
    }
    acc.into_iter()
        .map(|n| {
            let len = n.norm();
            if len > 0.0 { (n / len).into() } else { [0.0; 3] }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::tests::octahedron;

    #[test]
    fn octahedron_normals_point_along_the_vertex() {
        let m = octahedron();
        for w in [NormalWeighting::Area, NormalWeighting::Angle] {
            for (n, v) in vertex_normals(&m, w).iter().zip(m.vertices()) {
                for k in 0..3 {
                    assert!((n[k] - v[k]).abs() < 1e-12);
                }
            }
        }
    }

    #[test]
    fn angle_weighting_ignores_tessellation() {
        // A unit square in z=0 folded up along x=1 into z: the vertex at (1,0,0) sees one
        // face per side, but split the flat side into two triangles fanned at that vertex.
        // Angle weighting gives the 45° bisector either way; area weighting does not.
        let v = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.0], [1.0, 0.0, 1.0]];
        let f = vec![[0, 1, 2], [1, 3, 2], [1, 4, 3]];
        let m = TriMesh::new(v, f).unwrap();
        let n = vertex_normals(&m, NormalWeighting::Angle)[1];
        // Flat side: 45° + 45° of normal +z; the folded triangle: 90° of normal -x.
        let s = 0.5f64.sqrt();
        assert!((n[0] + s).abs() < 1e-12 && n[1].abs() < 1e-12 && (n[2] - s).abs() < 1e-12, "{n:?}");
    }
}
