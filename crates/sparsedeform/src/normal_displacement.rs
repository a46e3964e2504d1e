//! Scalar displacements along vertex normals: how far the detailed surface lies from each
//! vertex of the subdivided base, measured along that vertex's normal (§5, detail extraction).
//!
//! Two ways, the same quantity `h_i` with `detail ≈ base_i + h_i n_i`:
//! - [`ray_displacements`]: cast a ray from `base_i` along `+n_i` and along `−n_i` into the
//!   detailed mesh (any topology: a scan, a sculpt) and keep the nearer hit; where neither
//!   hits within `max_distance`, fall back to the nearest surface point `q` and take
//!   `(q − base_i)·n_i` (the fallbacks are counted). The BVH is parry's.
//! - [`direct_displacements`]: when the detailed mesh has the subdivided base's topology,
//!   `h_i = (detail_i − base_i)·n_i` (the tangential part is dropped).

use crate::mesh::{validate_faces, validate_points};
use crate::{Error, Result, Vec3};
use nalgebra::{Point3, Vector3};
use parry3d_f64::query::{PointQuery, Ray, RayCast};
use parry3d_f64::shape::TriMesh as ParryMesh;
use rayon::prelude::*;

/// Displacements of #V points and how many needed the nearest-point fallback.
#[derive(Debug, Clone, PartialEq)]
pub struct Displacements {
    /// `h_i`, #V.
    pub values: Vec<f64>,
    /// Points whose rays missed the surface in both directions (within `max_distance`).
    pub fallbacks: usize,
}

/// A detailed surface prepared for queries (its BVH built once).
pub struct DetailSurface {
    mesh: ParryMesh,
}

impl DetailSurface {
    /// Builds the BVH of `vertices` (#V) and `faces` (#T, validated).
    pub fn new(vertices: &[Vec3], faces: &[[usize; 3]]) -> Result<Self> {
        validate_faces(faces, vertices.len())?;
        validate_points("detail vertex", vertices)?;
        if vertices.len() > u32::MAX as usize {
            return Err(Error::InvalidInput(format!("the detail mesh has too many vertices ({})", vertices.len())));
        }
        let pts = vertices.iter().map(|q| Point3::new(q[0], q[1], q[2])).collect();
        let idx = faces.iter().map(|t| [t[0] as u32, t[1] as u32, t[2] as u32]).collect();
        let mesh = ParryMesh::new(pts, idx).map_err(|e| Error::InvalidInput(format!("the detail mesh cannot be indexed: {e:?}")))?;
        Ok(Self { mesh })
    }

    /// The signed distance along `n` (unit) from `p` to the surface: the nearer of the hits
    /// along `±n` within `max_distance`, or `None` when both miss. A ray that passes exactly
    /// through a vertex or along an edge of the surface can slip between its triangles by
    /// rounding; such a double miss is retried once from an origin moved `1e-7 · max_distance`
    /// sideways (an error of that order times the local slope).
    pub fn cast(&self, p: Vec3, n: Vec3, max_distance: f64) -> Option<f64> {
        let dir = Vector3::new(n[0], n[1], n[2]);
        let both = |origin: Point3<f64>| {
            let up = self.mesh.cast_local_ray(&Ray::new(origin, dir), max_distance, false);
            let down = self.mesh.cast_local_ray(&Ray::new(origin, -dir), max_distance, false);
            match (up, down) {
                (Some(a), Some(b)) => Some(if a <= b { a } else { -b }),
                (Some(a), None) => Some(a),
                (None, Some(b)) => Some(-b),
                (None, None) => None,
            }
        };
        let origin = Point3::new(p[0], p[1], p[2]);
        both(origin).or_else(|| {
            // Any unit vector perpendicular to n.
            let helper = if dir.x.abs() < 0.9 { Vector3::x() } else { Vector3::y() };
            let side = dir.cross(&helper).normalize();
            both(origin + side * (1e-7 * max_distance))
        })
    }

    /// `(q − p)·n` for the surface point `q` nearest to `p`.
    pub fn nearest_along(&self, p: Vec3, n: Vec3) -> f64 {
        let proj = self.mesh.project_local_point(&Point3::new(p[0], p[1], p[2]), false);
        (proj.point.coords - Vector3::from(p)).dot(&Vector3::from(n))
    }
}

/// [`DetailSurface::cast`] for every point (#V `points` with unit `normals`), in parallel,
/// with the nearest-point fallback. A zero normal (a degenerate vertex) gets `h = 0`.
#[track_caller]
pub fn ray_displacements(points: &[Vec3], normals: &[Vec3], surface: &DetailSurface, max_distance: f64) -> Displacements {
    assert_eq!(points.len(), normals.len(), "one normal per point");
    let out: Vec<(f64, bool)> = points
        .par_iter()
        .zip(normals.par_iter())
        .with_min_len(256)
        .map(|(&p, &n)| {
            if n == [0.0; 3] {
                return (0.0, false);
            }
            match surface.cast(p, n, max_distance) {
                Some(h) => (h, false),
                None => (surface.nearest_along(p, n), true),
            }
        })
        .collect();
    let fallbacks = out.iter().filter(|e| e.1).count();
    Displacements { values: out.into_iter().map(|e| e.0).collect(), fallbacks }
}

/// `(detail_i − points_i)·n_i` for corresponding points (#V each).
pub fn direct_displacements(points: &[Vec3], normals: &[Vec3], detail: &[Vec3]) -> Result<Vec<f64>> {
    if detail.len() != points.len() || normals.len() != points.len() {
        return Err(Error::ShapeMismatch { what: "detail vertex count", expected: points.len(), got: detail.len() });
    }
    validate_points("detail vertex", detail)?;
    Ok(points
        .par_iter()
        .zip(normals.par_iter())
        .zip(detail.par_iter())
        .map(|((p, n), d)| (0..3).map(|k| (d[k] - p[k]) * n[k]).sum())
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::normals::VertexNormalsOperator;

    /// The unit sphere of the geodesic tests (a Loop-subdivided octahedron, projected).
    fn sphere(levels: usize) -> (Vec<Vec3>, Vec<[usize; 3]>) {
        let m = crate::geodesic::tests::sphere(levels);
        (m.vertices().to_vec(), m.faces().to_vec())
    }

    #[test]
    fn finds_a_known_offset_surface() {
        // The detail surface is the base offset along its own vertex normals by a known
        // field h: a ray from each base vertex along its normal hits the offset vertex exactly.
        let (v, f) = sphere(3);
        let normals = VertexNormalsOperator::new(&f, v.len()).unwrap().compute(&v);
        let h: Vec<f64> = v.iter().map(|q| 0.02 * (5.0 * q[0]).sin() - 0.01 * q[2]).collect();
        let offset: Vec<Vec3> = v.iter().zip(&normals).zip(&h).map(|((p, n), &d)| [p[0] + d * n[0], p[1] + d * n[1], p[2] + d * n[2]]).collect();
        let surface = DetailSurface::new(&offset, &f).unwrap();
        let got = ray_displacements(&v, &normals, &surface, 0.2);
        assert_eq!(got.fallbacks, 0);
        for (i, (a, b)) in got.values.iter().zip(&h).enumerate() {
            assert!((a - b).abs() < 1e-6, "vertex {i}: {a} vs {b}");
        }
        let direct = direct_displacements(&v, &normals, &offset).unwrap();
        for (a, b) in direct.iter().zip(&h) {
            assert!((a - b).abs() < 1e-12);
        }
    }

    #[test]
    fn misses_fall_back_to_the_nearest_point() {
        // A detail patch that does not cover the base: rays from far vertices miss.
        let (v, f) = sphere(2);
        let normals = VertexNormalsOperator::new(&f, v.len()).unwrap().compute(&v);
        let patch = vec![[-0.2, -0.2, 1.1], [0.2, -0.2, 1.1], [0.0, 0.3, 1.1]];
        let surface = DetailSurface::new(&patch, &[[0, 1, 2]]).unwrap();
        let got = ray_displacements(&v, &normals, &surface, 0.5);
        assert!(got.fallbacks > 0 && got.fallbacks < v.len());
        // The north pole (vertex 4) hits the patch 0.1 above it.
        assert!((got.values[4] - 0.1).abs() < 1e-9, "{}", got.values[4]);
        assert!(got.values.iter().all(|h| h.is_finite()));
    }

    #[test]
    fn bad_input_is_an_error() {
        let (v, f) = sphere(0);
        assert!(DetailSurface::new(&v, &[[0, 1, 99]]).is_err());
        let mut nan = v.clone();
        nan[0][2] = f64::NAN;
        assert!(matches!(DetailSurface::new(&nan, &f), Err(Error::NonFinite { .. })));
        assert!(matches!(direct_displacements(&v, &v, &v[..3]), Err(Error::ShapeMismatch { .. })));
    }
    #[test]
    fn finds_a_piecewise_linear_heightfield_exactly() {
        // Vertical rays from z = 0 into a heightfield of another tessellation: the hit is the
        // barycentric interpolation of the heights over the triangle below the query point.
        let m = 30;
        let height = |x: f64, y: f64| 0.1 * (3.0 * x).sin() * (2.0 * y).cos() - 0.02;
        let mut v = Vec::new();
        for j in 0..=m {
            for i in 0..=m {
                let (x, y) = (-1.0 + 2.0 * i as f64 / m as f64, -1.0 + 2.0 * j as f64 / m as f64);
                v.push([x, y, height(x, y)]);
            }
        }
        let mut f = Vec::new();
        for j in 0..m {
            for i in 0..m {
                let a = j * (m + 1) + i;
                f.push([a, a + 1, a + m + 2]);
                f.push([a, a + m + 2, a + m + 1]);
            }
        }
        let surface = DetailSurface::new(&v, &f).unwrap();
        let mut seed = 17u64;
        let mut rnd = || {
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((seed >> 11) as f64) / ((1u64 << 53) as f64) * 1.8 - 0.9
        };
        let pts: Vec<Vec3> = (0..500).map(|_| [rnd(), rnd(), 0.0]).collect();
        let normals = vec![[0.0, 0.0, 1.0]; pts.len()];
        let got = ray_displacements(&pts, &normals, &surface, 1.0);
        assert_eq!(got.fallbacks, 0);
        let cell = 2.0 / m as f64;
        for (p, h) in pts.iter().zip(&got.values) {
            let (u, w) = ((p[0] + 1.0) / cell, (p[1] + 1.0) / cell);
            let (i, j) = (u.floor() as usize, w.floor() as usize);
            let (s, t) = (u - i as f64, w - j as f64);
            let z = |di: usize, dj: usize| v[(j + dj) * (m + 1) + i + di][2];
            // Lower triangle (a, a+1, a+m+2) when s ≥ t, upper (a, a+m+2, a+m+1) otherwise.
            let want = if s >= t { z(0, 0) + s * (z(1, 0) - z(0, 0)) + t * (z(1, 1) - z(1, 0)) } else { z(0, 0) + t * (z(0, 1) - z(0, 0)) + s * (z(1, 1) - z(0, 1)) };
            assert!((h - want).abs() < 1e-9, "{p:?}: {h} vs {want}");
        }
    }
}
