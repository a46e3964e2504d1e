//! The triangle mesh: validated vertices and faces, with adjacency, edges and bounds.

use crate::{Error, Result, Vec3};
use nalgebra::Vector3;

/// A triangle mesh with a fixed topology.
///
/// - `vertices`: #V positions.
/// - `faces`: #T triangles, counter-clockwise seen from outside, zero-based vertex indices.
///
/// Construction validates the input: at least one vertex and one face, finite
/// coordinates, indices in range, no triangle that repeats a vertex.
#[derive(Debug, Clone, PartialEq)]
pub struct TriMesh {
    vertices: Vec<Vec3>,
    faces: Vec<[usize; 3]>,
}

impl TriMesh {
    /// Validates and wraps `vertices` (#V) and `faces` (#T).
    pub fn new(vertices: Vec<Vec3>, faces: Vec<[usize; 3]>) -> Result<Self> {
        validate_faces(&faces, vertices.len())?;
        validate_points("vertex", &vertices)?;
        Ok(Self { vertices, faces })
    }

    /// The same topology with other positions (#V, checked).
    pub fn with_vertices(&self, vertices: Vec<Vec3>) -> Result<Self> {
        if vertices.len() != self.vertices.len() {
            return Err(Error::ShapeMismatch {
                what: "vertex count",
                expected: self.vertices.len(),
                got: vertices.len(),
            });
        }
        validate_points("vertex", &vertices)?;
        Ok(Self { vertices, faces: self.faces.clone() })
    }

    /// #V positions.
    pub fn vertices(&self) -> &[Vec3] {
        &self.vertices
    }

    /// #T triangles.
    pub fn faces(&self) -> &[[usize; 3]] {
        &self.faces
    }

    pub fn n_vertices(&self) -> usize {
        self.vertices.len()
    }

    pub fn n_faces(&self) -> usize {
        self.faces.len()
    }

    /// The undirected edges, #E × 2 with `a < b`, sorted.
    pub fn edges(&self) -> Vec<[usize; 2]> {
        edges(&self.faces)
    }

    /// Sorted neighbour lists, #V of them (vertices sharing an edge).
    pub fn vertex_neighbours(&self) -> Vec<Vec<usize>> {
        let mut adj = vec![Vec::new(); self.vertices.len()];
        for [a, b] in self.edges() {
            adj[a].push(b);
            adj[b].push(a);
        }
        for n in &mut adj {
            n.sort_unstable();
        }
        adj
    }

    /// For each triangle, the triangles sharing one of its edges (sorted, #T lists).
    pub fn face_neighbours(&self) -> Vec<Vec<usize>> {
        let mut by_edge: Vec<([usize; 2], usize)> = Vec::with_capacity(3 * self.faces.len());
        for (f, tri) in self.faces.iter().enumerate() {
            for k in 0..3 {
                by_edge.push((sorted_edge(tri[k], tri[(k + 1) % 3]), f));
            }
        }
        by_edge.sort_unstable();
        let mut adj = vec![Vec::new(); self.faces.len()];
        for group in by_edge.chunk_by(|a, b| a.0 == b.0) {
            for &(_, f) in group {
                for &(_, g) in group {
                    if f != g {
                        adj[f].push(g);
                    }
                }
            }
        }
        for n in &mut adj {
            n.sort_unstable();
            n.dedup();
        }
        adj
    }

    /// Axis-aligned bounds `(min, max)`.
    pub fn bounding_box(&self) -> (Vec3, Vec3) {
        bounding_box(&self.vertices)
    }

    /// The largest side of the bounding box: the unit of the paper's Table 2 error.
    pub fn largest_side(&self) -> f64 {
        let (lo, hi) = self.bounding_box();
        (0..3).map(|k| hi[k] - lo[k]).fold(0.0, f64::max)
    }

    /// Triangle areas, #T.
    pub fn face_areas(&self) -> Vec<f64> {
        self.faces.iter().map(|&t| 0.5 * self.face_cross(t).norm()).collect()
    }

    /// Unit triangle normals, #T (zero for a degenerate triangle).
    pub fn face_normals(&self) -> Vec<Vec3> {
        self.faces
            .iter()
            .map(|&t| {
                let n = self.face_cross(t);
                let len = n.norm();
                if len > 0.0 { (n / len).into() } else { [0.0; 3] }
            })
            .collect()
    }

    /// Mean edge length.
    pub fn mean_edge_length(&self) -> f64 {
        let e = self.edges();
        let sum: f64 = e.iter().map(|&[a, b]| (p(&self.vertices, a) - p(&self.vertices, b)).norm()).sum();
        sum / e.len().max(1) as f64
    }

    fn face_cross(&self, [a, b, c]: [usize; 3]) -> Vector3<f64> {
        let (pa, pb, pc) = (p(&self.vertices, a), p(&self.vertices, b), p(&self.vertices, c));
        (pb - pa).cross(&(pc - pa))
    }
}

/// Position `i` as an nalgebra vector.
#[inline]
pub(crate) fn p(v: &[Vec3], i: usize) -> Vector3<f64> {
    Vector3::from(v[i])
}

#[inline]
pub(crate) fn sorted_edge(a: usize, b: usize) -> [usize; 2] {
    if a < b { [a, b] } else { [b, a] }
}

/// The undirected edges of `faces`, #E × 2 with `a < b`, sorted.
pub fn edges(faces: &[[usize; 3]]) -> Vec<[usize; 2]> {
    let mut e: Vec<[usize; 2]> = faces
        .iter()
        .flat_map(|t| (0..3).map(move |k| sorted_edge(t[k], t[(k + 1) % 3])))
        .collect();
    e.sort_unstable();
    e.dedup();
    e
}

/// Axis-aligned bounds `(min, max)` of `points`; infinite bounds for no points.
pub fn bounding_box(points: &[Vec3]) -> (Vec3, Vec3) {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for q in points {
        for k in 0..3 {
            lo[k] = lo[k].min(q[k]);
            hi[k] = hi[k].max(q[k]);
        }
    }
    (lo, hi)
}

/// Errors unless every coordinate of `points` is finite; `what` names them in the message.
pub fn validate_points(what: &'static str, points: &[Vec3]) -> Result<()> {
    match points.iter().position(|q| q.iter().any(|x| !x.is_finite())) {
        Some(index) => Err(Error::NonFinite { what, index }),
        None => Ok(()),
    }
}

/// Errors unless `faces` is non-empty, indexes `n_vertices` vertices and repeats none in a face.
pub fn validate_faces(faces: &[[usize; 3]], n_vertices: usize) -> Result<()> {
    if n_vertices == 0 {
        return Err(Error::InvalidInput("the mesh has no vertices".into()));
    }
    if faces.is_empty() {
        return Err(Error::InvalidInput("the mesh has no faces".into()));
    }
    for (f, t) in faces.iter().enumerate() {
        if let Some(&index) = t.iter().find(|&&i| i >= n_vertices) {
            return Err(Error::InvalidInput(format!(
                "face {f} refers to vertex {index}, but the mesh has {n_vertices} vertices"
            )));
        }
        if t[0] == t[1] || t[1] == t[2] || t[0] == t[2] {
            return Err(Error::InvalidInput(format!("face {f} repeats a vertex: {t:?}")));
        }
    }
    Ok(())
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A regular octahedron of circumradius 1: 6 vertices, 8 faces, 12 edges.
    pub(crate) fn octahedron() -> TriMesh {
        let v = vec![
            [1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0],
            [0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0],
        ];
        let f = vec![
            [0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4],
            [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5],
        ];
        TriMesh::new(v, f).unwrap()
    }

    #[test]
    fn octahedron_counts_and_adjacency() {
        let m = octahedron();
        assert_eq!(m.edges().len(), 12);
        assert!(m.vertex_neighbours().iter().all(|n| n.len() == 4));
        assert!(m.face_neighbours().iter().all(|n| n.len() == 3));
        assert_eq!(m.largest_side(), 2.0);
        let area: f64 = m.face_areas().iter().sum();
        assert!((area - 4.0 * 3f64.sqrt()).abs() < 1e-12);
        // Outward normals: each points away from the origin.
        for (n, t) in m.face_normals().iter().zip(m.faces()) {
            let c = (p(m.vertices(), t[0]) + p(m.vertices(), t[1]) + p(m.vertices(), t[2])) / 3.0;
            assert!(Vector3::from(*n).dot(&c) > 0.0);
        }
    }

    #[test]
    fn rejects_bad_input() {
        let v = vec![[0.0; 3], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];
        assert!(matches!(TriMesh::new(v.clone(), vec![]), Err(Error::InvalidInput(_))));
        let e = TriMesh::new(v.clone(), vec![[0, 1, 3]]).unwrap_err();
        assert!(e.to_string().contains("vertex 3"), "{e}");
        assert!(TriMesh::new(v.clone(), vec![[0, 1, 1]]).unwrap_err().to_string().contains("repeats"));
        let mut bad = v.clone();
        bad[2][1] = f64::NAN;
        assert_eq!(
            TriMesh::new(bad, vec![[0, 1, 2]]).unwrap_err(),
            Error::NonFinite { what: "vertex", index: 2 }
        );
        let m = TriMesh::new(v, vec![[0, 1, 2]]).unwrap();
        assert!(matches!(m.with_vertices(vec![[0.0; 3]]), Err(Error::ShapeMismatch { .. })));
    }
}
