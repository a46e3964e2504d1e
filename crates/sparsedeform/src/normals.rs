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

/// Area-weighted unit vertex normals of one fixed topology, for per-frame use (the
/// fine-scale layer, Eq. 4): the vertex–face incidence is built once, and a frame computes
/// the face cross products and gathers them per vertex, both in parallel. Extraction and
/// synthesis of details use this same operator, so their normals agree exactly.
#[derive(Debug, Clone)]
pub struct VertexNormalsOperator {
    faces: Vec<[usize; 3]>,
    /// CSR of the incident faces of each vertex: vertex `i` has `incident[offsets[i]..offsets[i+1]]`.
    offsets: Vec<usize>,
    incident: Vec<u32>,
}

impl VertexNormalsOperator {
    /// For `faces` (#T) over `n_vertices` vertices (validated).
    pub fn new(faces: &[[usize; 3]], n_vertices: usize) -> crate::Result<Self> {
        crate::mesh::validate_faces(faces, n_vertices)?;
        if faces.len() > u32::MAX as usize {
            return Err(crate::Error::InvalidInput(format!("{} faces are too many for the normals operator", faces.len())));
        }
        let mut counts = vec![0usize; n_vertices + 1];
        for t in faces {
            for &i in t {
                counts[i + 1] += 1;
            }
        }
        for i in 0..n_vertices {
            counts[i + 1] += counts[i];
        }
        let offsets = counts.clone();
        let mut fill = counts;
        let mut incident = vec![0u32; 3 * faces.len()];
        for (f, t) in faces.iter().enumerate() {
            for &i in t {
                incident[fill[i]] = f as u32;
                fill[i] += 1;
            }
        }
        Ok(Self { faces: faces.to_vec(), offsets, incident })
    }

    /// #V.
    pub fn n_vertices(&self) -> usize {
        self.offsets.len() - 1
    }

    /// Normals of `vertices` (#V) into `out` (#V); `cross` is a reusable #T work buffer.
    /// A vertex whose faces cancel out gets a zero normal.
    #[track_caller]
    pub fn compute_into(&self, vertices: &[Vec3], cross: &mut Vec<Vec3>, out: &mut [Vec3]) {
        use rayon::prelude::*;
        assert_eq!(vertices.len(), self.n_vertices(), "normals: vertex count");
        assert_eq!(out.len(), self.n_vertices(), "normals: output length");
        cross.resize(self.faces.len(), [0.0; 3]);
        cross.par_iter_mut().zip(self.faces.par_iter()).with_min_len(4096).for_each(|(c, t)| {
            let (a, b, d) = (vertices[t[0]], vertices[t[1]], vertices[t[2]]);
            let u = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
            let v = [d[0] - a[0], d[1] - a[1], d[2] - a[2]];
            *c = [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]];
        });
        let cross = &cross[..];
        out.par_iter_mut().enumerate().with_min_len(4096).for_each(|(i, n)| {
            let mut s = [0.0; 3];
            for &f in &self.incident[self.offsets[i]..self.offsets[i + 1]] {
                let c = cross[f as usize];
                s[0] += c[0];
                s[1] += c[1];
                s[2] += c[2];
            }
            let len = (s[0] * s[0] + s[1] * s[1] + s[2] * s[2]).sqrt();
            *n = if len > 0.0 { [s[0] / len, s[1] / len, s[2] / len] } else { [0.0; 3] };
        });
    }

    /// Normals of `vertices` (#V), a new vector.
    #[track_caller]
    pub fn compute(&self, vertices: &[Vec3]) -> Vec<Vec3> {
        let mut out = vec![[0.0; 3]; vertices.len()];
        self.compute_into(vertices, &mut Vec::new(), &mut out);
        out
    }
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
    #[test]
    fn operator_equals_area_weighting() {
        let m = octahedron();
        let moved: Vec<Vec3> = m.vertices().iter().enumerate().map(|(i, v)| [v[0] * (1.0 + 0.1 * i as f64), v[1] - 0.05 * i as f64, v[2] * 0.7]).collect();
        let op = VertexNormalsOperator::new(m.faces(), m.n_vertices()).unwrap();
        let want = vertex_normals_of(&moved, m.faces(), NormalWeighting::Area);
        for (a, b) in op.compute(&moved).iter().zip(&want) {
            for k in 0..3 {
                assert!((a[k] - b[k]).abs() < 1e-14);
            }
        }
        assert!(VertexNormalsOperator::new(&[[0, 1, 7]], 3).is_err());
    }
}
