//! Closest points on a scan surface: a BVH over its triangles (parry3d), with the face,
//! its normal and whether the point fell on the scan's boundary (§5, template fitting).
//!
//! A closest point on a hole's rim or an open border is not a real correspondence (the true
//! one is missing from the scan), so [`ScanSurface::closest_point`] marks it and the fitting
//! rejects it (Amberg et al. 2007, §3.3). Edges of three or more triangles (common in raw
//! scans and in simplified meshes) are treated the same way: no one side, no reliable normal.

use crate::mesh::{p, sorted_edge};
use crate::{Error, Result, TriMesh, Vec3};
use nalgebra::{Point3, Vector3};
use parry3d_f64::query::PointQueryWithLocation;
use parry3d_f64::shape::TriMesh as ParryTriMesh;
use std::collections::HashMap;

/// The closest point on the surface to a query point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SurfaceHit {
    /// The closest point on the surface.
    pub point: Vec3,
    /// Distance from the query to `point`.
    pub distance: f64,
    /// The triangle that holds `point`.
    pub face: usize,
    /// Unit normal of that triangle (zero for a zero-area triangle).
    pub normal: Vec3,
    /// Whether `point` lies on a boundary edge or boundary vertex of the surface.
    pub on_boundary: bool,
}

/// Edge-manifold checks of a triangle mesh: edges shared by more than two triangles and
/// triangles of (numerically) zero area.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct MeshDefects {
    /// Edges (`a < b`, sorted) with three or more incident triangles.
    pub non_manifold_edges: Vec<[usize; 2]>,
    /// Triangles whose area is below `1e-14` times the squared largest bounding-box side.
    pub degenerate_faces: Vec<usize>,
    /// Number of boundary edges (one incident triangle): holes and open borders.
    pub boundary_edges: usize,
}

impl MeshDefects {
    /// Examines `mesh`.
    pub fn of(mesh: &TriMesh) -> Self {
        let counts = edge_face_counts(mesh.faces());
        let mut non_manifold_edges: Vec<[usize; 2]> = counts.iter().filter(|(_, &c)| c > 2).map(|(&e, _)| e).collect();
        non_manifold_edges.sort_unstable();
        let boundary_edges = counts.values().filter(|&&c| c == 1).count();
        let side = mesh.largest_side();
        let min_area = 1e-14 * side * side;
        let degenerate_faces = mesh.face_areas().iter().enumerate().filter(|(_, &a)| a <= min_area).map(|(f, _)| f).collect();
        Self { non_manifold_edges, degenerate_faces, boundary_edges }
    }

    /// An [`Error::InvalidInput`] naming the first defect of `what` (e.g. "the template"), if
    /// any: non-manifold edges always, degenerate triangles only with `reject_degenerate`.
    pub fn check(&self, what: &str, reject_degenerate: bool) -> Result<()> {
        if let Some(e) = self.non_manifold_edges.first() {
            return Err(Error::InvalidInput(format!(
                "{what} is not edge-manifold: {} edge(s) are shared by three or more triangles, the first between vertices {} and {}",
                self.non_manifold_edges.len(),
                e[0],
                e[1]
            )));
        }
        if reject_degenerate {
            if let Some(f) = self.degenerate_faces.first() {
                return Err(Error::InvalidInput(format!(
                    "{what} has {} zero-area triangle(s), the first is triangle {f}",
                    self.degenerate_faces.len()
                )));
            }
        }
        Ok(())
    }
}

fn edge_face_counts(faces: &[[usize; 3]]) -> HashMap<[usize; 2], u32> {
    let mut counts: HashMap<[usize; 2], u32> = HashMap::with_capacity(3 * faces.len() / 2 + 1);
    for t in faces {
        for k in 0..3 {
            *counts.entry(sorted_edge(t[k], t[(k + 1) % 3])).or_insert(0) += 1;
        }
    }
    counts
}

/// A scan prepared for closest-point queries: its BVH, face normals and boundary.
pub struct ScanSurface {
    mesh: TriMesh,
    bvh: ParryTriMesh,
    normals: Vec<Vec3>,
    /// Boundary and non-manifold edges (`a < b`), sorted, for binary search.
    boundary_edges: Vec<[usize; 2]>,
    /// Per vertex: lies on a boundary edge.
    boundary_vertex: Vec<bool>,
}

impl ScanSurface {
    /// Builds the BVH. Hits on non-manifold edges count as boundary hits; zero-area
    /// triangles are kept but their hits have a zero normal. Use [`MeshDefects`] to report them.
    pub fn new(mesh: &TriMesh) -> Result<Self> {
        let pts: Vec<Point3<f64>> = mesh.vertices().iter().map(|&q| Point3::from(q)).collect();
        if mesh.n_vertices() > u32::MAX as usize {
            return Err(Error::InvalidInput("the scan has too many vertices for the BVH (more than 2³²)".into()));
        }
        let idx: Vec<[u32; 3]> = mesh.faces().iter().map(|t| [t[0] as u32, t[1] as u32, t[2] as u32]).collect();
        let bvh = ParryTriMesh::new(pts, idx).map_err(|e| Error::InvalidInput(format!("the scan cannot be indexed: {e:?}")))?;
        let counts = edge_face_counts(mesh.faces());
        let mut boundary_edges: Vec<[usize; 2]> = counts.iter().filter(|(_, &c)| c != 2).map(|(&e, _)| e).collect();
        boundary_edges.sort_unstable();
        let mut boundary_vertex = vec![false; mesh.n_vertices()];
        for &[a, b] in &boundary_edges {
            boundary_vertex[a] = true;
            boundary_vertex[b] = true;
        }
        Ok(Self { normals: mesh.face_normals(), mesh: mesh.clone(), bvh, boundary_edges, boundary_vertex })
    }

    /// The scan mesh.
    pub fn mesh(&self) -> &TriMesh {
        &self.mesh
    }

    /// The closest point on the surface to `q`.
    pub fn closest_point(&self, q: Vec3) -> SurfaceHit {
        let (proj, (face, location)) = self.bvh.project_local_point_and_get_location(&Point3::from(q), false);
        let face = face as usize;
        let t = self.mesh.faces()[face];
        let point: Vec3 = proj.point.into();
        let distance = (Vector3::from(point) - Vector3::from(q)).norm();
        // The feature the point lies on, from the barycentric coordinates: a vertex (one
        // non-zero), an edge (two) or the interior (three, never on the boundary).
        let bary = location.barycentric_coordinates().unwrap_or([1.0 / 3.0; 3]);
        let on: Vec<usize> = (0..3).filter(|&k| bary[k] > 1e-9).map(|k| t[k]).collect();
        let on_boundary = match on.as_slice() {
            [v] => self.boundary_vertex[*v],
            [a, b] => self.boundary_edges.binary_search(&sorted_edge(*a, *b)).is_ok(),
            _ => false,
        };
        SurfaceHit { point, distance, face, normal: self.normals[face], on_boundary }
    }

    /// The distance of every point of `qs` to the surface (in parallel): e.g. how far a
    /// known true pose lies from a simulated scan of it, the floor of a fit's distance.
    /// A non-finite point is an error.
    pub fn distances(&self, qs: &[Vec3]) -> Result<Vec<f64>> {
        use rayon::prelude::*;
        if let Some(index) = qs.iter().position(|q| q.iter().any(|c| !c.is_finite())) {
            return Err(Error::NonFinite { what: "query point", index });
        }
        Ok(qs.par_iter().with_min_len(256).map(|&q| self.closest_point(q).distance).collect())
    }

    /// The barycentre of triangle `f`, for tests and diagnostics.
    pub fn face_centre(&self, f: usize) -> Vec3 {
        let v = self.mesh.vertices();
        let t = self.mesh.faces()[f];
        ((p(v, t[0]) + p(v, t[1]) + p(v, t[2])) / 3.0).into()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::tests::octahedron;

    /// An n × n grid of unit squares in z = 0, two triangles each: an open sheet.
    pub(crate) fn grid(n: usize) -> TriMesh {
        let mut v = Vec::new();
        for j in 0..=n {
            for i in 0..=n {
                v.push([i as f64, j as f64, 0.0]);
            }
        }
        let id = |i: usize, j: usize| j * (n + 1) + i;
        let mut f = Vec::new();
        for j in 0..n {
            for i in 0..n {
                f.push([id(i, j), id(i + 1, j), id(i + 1, j + 1)]);
                f.push([id(i, j), id(i + 1, j + 1), id(i, j + 1)]);
            }
        }
        TriMesh::new(v, f).unwrap()
    }

    #[test]
    fn projects_onto_faces_and_flags_the_boundary() {
        let s = ScanSurface::new(&grid(4)).unwrap();
        let h = s.closest_point([1.3, 2.6, 0.7]);
        assert!((h.point[0] - 1.3).abs() < 1e-12 && (h.point[1] - 2.6).abs() < 1e-12 && h.point[2].abs() < 1e-12);
        assert!((h.distance - 0.7).abs() < 1e-12);
        assert!((h.normal[2] - 1.0).abs() < 1e-12);
        assert!(!h.on_boundary);
        // Beyond the sheet's edge x = 4: the closest point is on the border.
        let h = s.closest_point([5.0, 2.5, 0.0]);
        assert!((h.point[0] - 4.0).abs() < 1e-12 && h.on_boundary);
        // Beyond a corner: a boundary vertex.
        let h = s.closest_point([-1.0, -1.0, 0.3]);
        assert!(h.point[0].abs() < 1e-12 && h.point[1].abs() < 1e-12 && h.on_boundary);
        // A closed surface has no boundary.
        let o = ScanSurface::new(&octahedron()).unwrap();
        assert!(!o.closest_point([3.0, 0.0, 0.0]).on_boundary);
        assert!((o.closest_point([3.0, 0.0, 0.0]).distance - 2.0).abs() < 1e-12);
    }

    #[test]
    fn distances_of_many_points() {
        let s = ScanSurface::new(&grid(4)).unwrap();
        let q = vec![[1.3, 2.6, 0.7], [5.0, 2.5, 0.0], [-3.0, -4.0, 0.0], [2.0, 2.0, -1.5]];
        let d = s.distances(&q).unwrap();
        for (got, want) in d.iter().zip([0.7, 1.0, 5.0, 1.5]) {
            assert!((got - want).abs() < 1e-12, "{got} vs {want}");
        }
        let bad = vec![[0.0, 0.0, 0.0], [f64::NAN, 0.0, 0.0]];
        assert!(matches!(s.distances(&bad), Err(Error::NonFinite { what: "query point", index: 1 })));
    }

    #[test]
    fn reports_non_manifold_and_degenerate_meshes() {
        // Three triangles on one edge (0, 1).
        let v = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [2.0, 0.0, 0.0]];
        let m = TriMesh::new(v, vec![[0, 1, 2], [1, 0, 3], [0, 1, 4], [0, 1, 5]]).unwrap();
        let d = MeshDefects::of(&m);
        assert_eq!(d.non_manifold_edges, vec![[0, 1]]);
        assert_eq!(d.degenerate_faces, vec![3]);
        let e = d.check("the template", false).unwrap_err().to_string();
        assert!(e.contains("not edge-manifold") && e.contains("vertices 0 and 1"), "{e}");
        // A scan may be non-manifold: hits on that edge count as boundary hits.
        let s = ScanSurface::new(&m).unwrap();
        assert!(s.closest_point([0.5, 0.0, -0.2]).on_boundary);
        let m = TriMesh::new(m.vertices().to_vec(), vec![[0, 1, 2], [0, 1, 5]]).unwrap();
        let e = MeshDefects::of(&m).check("the template", true).unwrap_err().to_string();
        assert!(e.contains("zero-area") && e.contains("triangle 1"), "{e}");
        assert_eq!(MeshDefects::of(&octahedron()), MeshDefects::default());
    }
}
