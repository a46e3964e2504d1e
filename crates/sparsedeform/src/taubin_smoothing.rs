//! Taubin λ|μ smoothing (Taubin 1995, "A signal processing approach to fair surface
//! design"): the low-pass filter that separates a single-resolution example into a smooth
//! base and the detail it removed (§5, for examples whose detail lives in the mesh itself,
//! like samba's dress folds or the face's wrinkles).
//!
//! Each iteration is two umbrella steps, `v ← v + λ L(v)` then `v ← v + μ L(v)` with
//! `L(v)_i = mean_{j ∈ N(i)} v_j − v_i`, `λ > 0 > μ`, `|μ| > λ`: the first shrinks, the second
//! inflates back, so the mesh keeps its volume (unlike plain Laplacian smoothing) while
//! frequencies above the pass band `k_pb = 1/λ + 1/μ` are damped.
//!
//! Two variants. Classic (`normal_only = false`): every vertex moves by its umbrella vector;
//! boundary vertices are smoothed along the boundary only (their neighbours over boundary
//! edges), and a vertex on a non-manifold boundary stays put. Normal-only (the default, for
//! the fine-scale layer): each interior vertex moves only along its current (area-weighted)
//! vertex normal by the normal part of its umbrella vector, and boundary vertices stay put.
//! The umbrella vector of an irregular triangulation has a large tangential part that only
//! re-meshes the surface; dropped, the smoothed vertex stays over its original, so the detail
//! it removed is (nearly) a displacement along the normal, which is what the fine-scale layer
//! can store (§5). The normal-only variant also weighs each neighbour by its inverse edge
//! length in the input mesh (the scale-dependent umbrella of Fujiwara 1995 and Desbrun et
//! al. 1999, normalised to sum to one; fixed for all iterations, so the filter stays linear):
//! with uniform weights a vertex of a long sliver triangle is pulled halfway to its far
//! neighbours in one step (the face set's 1.4-long triangles along the mouth line beside 0.015
//! edges: up to 0.45 per iteration), which corrupts the smooth base there; inverse lengths make
//! the far neighbours count as little as their distance says. On a regular mesh both weightings
//! agree. A vertex with an edge longer than [`LONG_EDGE_FACTOR`] times the median edge stays
//! put, like the boundary: the normal of a sliver's vertex is the sliver's, not the surface's,
//! so moving along it only folds the sliver (the face set: 398 such vertices, none on samba,
//! the horse or the demo hand).

use crate::mesh::{sorted_edge, validate_faces, validate_points};
use crate::{Error, Result, Vec3};
use rayon::prelude::*;

/// In the normal-only variant, vertices with an edge longer than this many median edge
/// lengths (of the input mesh) are kept fixed.
pub const LONG_EDGE_FACTOR: f64 = 10.0;

/// Options of [`taubin_smoothing`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TaubinOptions {
    /// λ|μ iterations, the strength (default 10; 0 leaves the mesh unchanged).
    pub iterations: usize,
    /// The shrinking step λ, in (0, 1) (default 0.5).
    pub lambda: f64,
    /// The inflating step μ, negative with `|μ| > λ` (default −0.53).
    pub mu: f64,
    /// Move interior vertices along their normals only, weigh neighbours by inverse edge
    /// length and keep the boundary and the vertices of very long edges
    /// ([`LONG_EDGE_FACTOR`]) fixed (default true); false: the classic (uniform) umbrella
    /// steps.
    pub normal_only: bool,
}

impl Default for TaubinOptions {
    fn default() -> Self {
        Self { iterations: 10, lambda: 0.5, mu: -0.53, normal_only: true }
    }
}

impl TaubinOptions {
    /// Errors for steps outside `0 < λ < 1`, `μ < −λ`, `μ > −1`.
    pub fn validate(&self) -> Result<()> {
        if !(self.lambda > 0.0 && self.lambda < 1.0) {
            return Err(Error::InvalidInput(format!("Taubin λ must be in (0, 1), got {}", self.lambda)));
        }
        if !(self.mu < -self.lambda && self.mu > -1.0) {
            return Err(Error::InvalidInput(format!("Taubin μ must be in (−1, −λ) = (−1, {}), got {}", -self.lambda, self.mu)));
        }
        Ok(())
    }
}

/// The neighbours used by the smoothing step of each vertex, as CSR, with their weights
/// (each row sums to one).
struct Umbrella {
    offsets: Vec<usize>,
    neighbours: Vec<usize>,
    weights: Vec<f64>,
}

impl Umbrella {
    /// With `fix_boundary`, every boundary vertex gets no neighbours (it stays put).
    fn new(faces: &[[usize; 3]], n: usize, fix_boundary: bool) -> Self {
        let mut e: Vec<[usize; 2]> = faces.iter().flat_map(|t| (0..3).map(move |k| sorted_edge(t[k], t[(k + 1) % 3]))).collect();
        e.sort_unstable();
        let mut all = vec![Vec::new(); n];
        let mut boundary = vec![Vec::new(); n];
        for group in e.chunk_by(|a, b| a == b) {
            let [a, b] = group[0];
            all[a].push(b);
            all[b].push(a);
            if group.len() == 1 {
                boundary[a].push(b);
                boundary[b].push(a);
            }
        }
        let mut offsets = vec![0];
        let mut neighbours = Vec::new();
        for i in 0..n {
            match boundary[i].len() {
                0 => neighbours.extend_from_slice(&all[i]),
                2 if !fix_boundary => neighbours.extend_from_slice(&boundary[i]),
                _ => {} // a corner of a non-manifold boundary, or any boundary vertex when fixed
            }
            offsets.push(neighbours.len());
        }
        let mut u = Self { offsets, neighbours, weights: Vec::new() };
        u.weigh(|_, _| 1.0);
        u
    }

    /// Sets every neighbour's weight to `w(i, j)`, normalised per row.
    fn weigh(&mut self, w: impl Fn(usize, usize) -> f64) {
        self.weights = vec![0.0; self.neighbours.len()];
        for i in 0..self.offsets.len() - 1 {
            let r = self.offsets[i]..self.offsets[i + 1];
            let raw: Vec<f64> = self.neighbours[r.clone()].iter().map(|&j| w(i, j)).collect();
            let sum: f64 = raw.iter().sum();
            for (out, x) in self.weights[r].iter_mut().zip(raw) {
                *out = x / sum;
            }
        }
    }

    /// Inverse edge-length weights from `vertices` (coincident neighbours: a tiny floor).
    fn scale_dependent(&mut self, vertices: &[Vec3]) {
        self.weigh(|i, j| {
            let l = (0..3).map(|k| (vertices[i][k] - vertices[j][k]).powi(2)).sum::<f64>().sqrt();
            1.0 / l.max(1e-150)
        });
    }

    /// Removes the neighbours of every pinned vertex, so it stays put.
    fn pin(&mut self, pinned: &[bool]) {
        let mut offsets = vec![0];
        let mut neighbours = Vec::with_capacity(self.neighbours.len());
        let mut weights = Vec::with_capacity(self.weights.len());
        for (i, &fixed) in pinned.iter().enumerate() {
            if !fixed {
                neighbours.extend_from_slice(&self.neighbours[self.offsets[i]..self.offsets[i + 1]]);
                weights.extend_from_slice(&self.weights[self.offsets[i]..self.offsets[i + 1]]);
            }
            offsets.push(neighbours.len());
        }
        self.offsets = offsets;
        self.neighbours = neighbours;
        self.weights = weights;
    }

    /// One umbrella step from `from` into `to`; with `normals`, only its normal part.
    fn step(&self, from: &[Vec3], to: &mut [Vec3], factor: f64, normals: Option<&[Vec3]>) {
        to.par_iter_mut().enumerate().with_min_len(2048).for_each(|(i, out)| {
            let r = self.offsets[i]..self.offsets[i + 1];
            let v = from[i];
            if r.is_empty() {
                *out = v;
                return;
            }
            let mut m = [0.0; 3];
            for (&j, &w) in self.neighbours[r.clone()].iter().zip(&self.weights[r]) {
                for k in 0..3 {
                    m[k] += w * from[j][k];
                }
            }
            let mut d = [0.0; 3];
            for k in 0..3 {
                d[k] = factor * (m[k] - v[k]);
            }
            if let Some(nrm) = normals {
                let n = nrm[i];
                let along = d[0] * n[0] + d[1] * n[1] + d[2] * n[2];
                d = [along * n[0], along * n[1], along * n[2]];
            }
            for k in 0..3 {
                out[k] = v[k] + d[k];
            }
        });
    }
}

/// The edges longer than [`LONG_EDGE_FACTOR`] times the median edge length.
fn long_edges(vertices: &[Vec3], faces: &[[usize; 3]]) -> Vec<[usize; 2]> {
    let edges = crate::mesh::edges(faces);
    let len = |e: &[usize; 2]| (0..3).map(|k| (vertices[e[0]][k] - vertices[e[1]][k]).powi(2)).sum::<f64>().sqrt();
    let mut l: Vec<f64> = edges.iter().map(len).collect();
    if l.is_empty() {
        return Vec::new();
    }
    let mid = l.len() / 2;
    let median = *l.select_nth_unstable_by(mid, f64::total_cmp).1;
    edges.into_iter().filter(|e| len(e) > LONG_EDGE_FACTOR * median).collect()
}

/// `vertices` (#V) of the mesh `faces` (#T) after `options.iterations` λ|μ iterations;
/// the vertices listed in `fixed` stay where they are (the fine-scale layer pins the control
/// points, so a smoothed base still passes through the captured control positions).
pub fn taubin_smoothing(vertices: &[Vec3], faces: &[[usize; 3]], fixed: &[usize], options: &TaubinOptions) -> Result<Vec<Vec3>> {
    validate_faces(faces, vertices.len())?;
    validate_points("vertex", vertices)?;
    options.validate()?;
    let mut umbrella = Umbrella::new(faces, vertices.len(), options.normal_only);
    if options.normal_only {
        umbrella.scale_dependent(vertices);
    }
    let mut pinned = vec![false; vertices.len()];
    for &i in fixed {
        if i >= vertices.len() {
            return Err(Error::IndexOutOfRange { what: "fixed vertex", index: i, len: vertices.len() });
        }
        pinned[i] = true;
    }
    if options.normal_only {
        for [a, b] in long_edges(vertices, faces) {
            pinned[a] = true;
            pinned[b] = true;
        }
    }
    umbrella.pin(&pinned);
    let mut a = vertices.to_vec();
    let mut b = vec![[0.0; 3]; vertices.len()];
    let normals_op = if options.normal_only { Some(crate::normals::VertexNormalsOperator::new(faces, vertices.len())?) } else { None };
    let mut normals = vec![[0.0; 3]; vertices.len()];
    for _ in 0..options.iterations {
        let n = normals_op.as_ref().map(|op| {
            op.compute_into(&a, &mut normals);
            &normals[..]
        });
        umbrella.step(&a, &mut b, options.lambda, n);
        let n = normals_op.as_ref().map(|op| {
            op.compute_into(&b, &mut normals);
            &normals[..]
        });
        umbrella.step(&b, &mut a, options.mu, n);
    }
    Ok(a)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The unit sphere of the geodesic tests (a Loop-subdivided octahedron, projected).
    fn sphere(levels: usize) -> (Vec<Vec3>, Vec<[usize; 3]>) {
        let m = crate::geodesic::tests::sphere(levels);
        (m.vertices().to_vec(), m.faces().to_vec())
    }

    fn volume(v: &[Vec3], f: &[[usize; 3]]) -> f64 {
        f.iter().map(|t| {
            let (a, b, c) = (v[t[0]], v[t[1]], v[t[2]]);
            (a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0]) + a[2] * (b[0] * c[1] - b[1] * c[0])) / 6.0
        }).sum()
    }

    #[test]
    fn removes_bumps_and_keeps_volume() {
        let (v, f) = sphere(4);
        // Smoothing is linear: smooth(bumpy) − smooth(sphere) is the filtered bump field.
        let bump = |q: &Vec3| 0.03 * (20.0 * q[0]).sin() * (16.0 * q[1]).cos();
        let bumpy: Vec<Vec3> = v.iter().map(|q| {
            let r = 1.0 + bump(q);
            [q[0] * r, q[1] * r, q[2] * r]
        }).collect();
        let opts = TaubinOptions { iterations: 20, normal_only: false, ..Default::default() };
        let (s, s0) = (taubin_smoothing(&bumpy, &f, &[], &opts).unwrap(), taubin_smoothing(&v, &f, &[], &opts).unwrap());
        let rms = |x: &mut dyn Iterator<Item = f64>| {
            let (s, c) = x.fold((0.0, 0.0), |(s, c), e| (s + e * e, c + 1.0));
            (s / c).sqrt()
        };
        let left = rms(&mut s.iter().zip(&s0).map(|(a, b)| (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>().sqrt()));
        let before = rms(&mut v.iter().map(|q| bump(q)));
        assert!(left < 0.4 * before, "bump left {left} of {before} (RMS)");
        // Volume-preserving: plain Laplacian smoothing (μ → 0) shrinks the sphere; Taubin not.
        let (v0, vs) = (volume(&v, &f), volume(&s0, &f));
        assert!((vs - v0).abs() < 0.02 * v0, "volume {vs} vs {v0}");
    }

    /// The triangles of an `n × n` vertex grid, row-major.
    fn grid_faces(n: usize) -> Vec<[usize; 3]> {
        let mut faces = Vec::new();
        for y in 0..n - 1 {
            for x in 0..n - 1 {
                let a = y * n + x;
                faces.push([a, a + 1, a + n + 1]);
                faces.push([a, a + n + 1, a + n]);
            }
        }
        faces
    }

    #[test]
    fn planes_and_zero_iterations_are_fixed_points() {
        let (v, f) = sphere(1);
        let same = taubin_smoothing(&v, &f, &[], &TaubinOptions { iterations: 0, ..Default::default() }).unwrap();
        assert_eq!(same, v);
        // A flat grid with a boundary: interior and boundary vertices stay in the plane.
        let n = 6;
        let grid: Vec<Vec3> = (0..n * n).map(|i| [(i % n) as f64, (i / n) as f64, 0.3 * (i % n) as f64]).collect();
        let faces = grid_faces(n);
        let s = taubin_smoothing(&grid, &faces, &[14], &TaubinOptions { normal_only: false, ..Default::default() }).unwrap();
        assert_eq!(s[14], grid[14]);
        for q in &s {
            assert!((q[2] - 0.3 * q[0]).abs() < 1e-12);
        }
    }

    #[test]
    fn bad_input_is_an_error() {
        let (v, f) = sphere(0);
        assert!(matches!(taubin_smoothing(&v, &f, &[6], &TaubinOptions::default()), Err(Error::IndexOutOfRange { .. })));
        assert!(taubin_smoothing(&v, &f, &[], &TaubinOptions { lambda: 0.0, ..Default::default() }).is_err());
        assert!(taubin_smoothing(&v, &f, &[], &TaubinOptions { mu: -0.4, ..Default::default() }).is_err());
        let mut nan = v.clone();
        nan[1][0] = f64::NAN;
        assert!(matches!(taubin_smoothing(&nan, &f, &[], &TaubinOptions::default()), Err(Error::NonFinite { index: 1, .. })));
    }
    #[test]
    fn normal_only_smoothing_moves_along_normals_and_keeps_the_boundary() {
        // A bumpy open grid: vertices move vertically (the grid's normal) only, the boundary not at all.
        let n = 21;
        let grid: Vec<Vec3> = (0..n * n).map(|i| {
            let (x, y) = ((i % n) as f64 / 10.0, (i / n) as f64 / 10.0);
            [x + 0.02 * (7.0 * y).sin(), y, 0.02 * (40.0 * x).sin() * (37.0 * y).cos()]
        }).collect();
        let faces = grid_faces(n);
        let s = taubin_smoothing(&grid, &faces, &[], &TaubinOptions::default()).unwrap();
        let mut moved = 0.0f64;
        for (i, (a, b)) in s.iter().zip(&grid).enumerate() {
            let (x, y) = (i % n, i / n);
            if x == 0 || y == 0 || x == n - 1 || y == n - 1 {
                assert_eq!(a, b, "boundary vertex {i} moved");
            }
            // Tangential motion is second order in the bump slope: far below the normal motion.
            let t = ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt();
            assert!(t < 0.2 * (a[2] - b[2]).abs() + 1e-4, "vertex {i}: tangential {t}");
            moved = moved.max((a[2] - b[2]).abs());
        }
        assert!(moved > 0.005, "the bumps are smoothed: {moved}");
    }

    #[test]
    fn far_neighbours_of_a_sliver_fan_barely_pull() {
        // A fan around a vertex 0.005 above the plane of its four near neighbours (0.01 away),
        // with four far neighbours (1 away) up on a cone at z = 0.5. Uniform weights would pull
        // the centre a quarter of the way up the cone (λ · 0.245 ≈ 0.12 in one step); inverse
        // edge lengths keep it near the plane its near neighbours define.
        let mut v: Vec<Vec3> = vec![[0.0, 0.0, 0.005]];
        for k in 0..8 {
            let a = k as f64 * std::f64::consts::PI / 4.0;
            let (r, z) = if k % 2 == 0 { (0.01, 0.0) } else { (1.0, 0.5) };
            v.push([r * a.cos(), r * a.sin(), z]);
        }
        let f: Vec<[usize; 3]> = (0..8).map(|k| [0, 1 + k, 1 + (k + 1) % 8]).collect();
        let s = taubin_smoothing(&v, &f, &[], &TaubinOptions { iterations: 1, ..Default::default() }).unwrap();
        assert!((s[0][2] - v[0][2]).abs() < 0.01, "centre moved to {:?}", s[0]);
        assert_eq!(&s[1..], &v[1..], "the boundary stays");
    }

    #[test]
    fn vertices_of_very_long_edges_stay_put() {
        // A closed bumpy sphere with one vertex pulled far out: its edges are far longer than
        // the median, so it and its neighbours stay, while the rest is smoothed.
        let (mut v, f) = sphere(3);
        for (i, q) in v.iter_mut().enumerate() {
            let r = 1.0 + 0.02 * ((i * 7919) % 13) as f64 / 13.0;
            *q = [q[0] * r, q[1] * r, q[2] * r];
        }
        v[0] = [v[0][0] * 20.0, v[0][1] * 20.0, v[0][2] * 20.0];
        let s = taubin_smoothing(&v, &f, &[], &TaubinOptions::default()).unwrap();
        let ring: Vec<usize> = crate::mesh::edges(&f).into_iter().filter(|e| e.contains(&0)).map(|e| if e[0] == 0 { e[1] } else { e[0] }).collect();
        assert!(!ring.is_empty());
        for &i in std::iter::once(&0).chain(&ring) {
            assert_eq!(s[i], v[i], "vertex {i} of a long edge moved");
        }
        let moved = s.iter().zip(&v).filter(|(a, b)| a != b).count();
        assert!(moved > v.len() / 2, "the rest is smoothed: {moved} of {} moved", v.len());
        // The classic variant keeps no such rule.
        let c = taubin_smoothing(&v, &f, &[], &TaubinOptions { normal_only: false, ..Default::default() }).unwrap();
        assert_ne!(c[0], v[0]);
    }
}
