//! Embedded deformation graph (Sumner, Schmid & Pauly 2007, "Embedded deformation for shape
//! manipulation"), with exact rotations per node: the coarse, large-rotation stage of
//! template fitting ([`crate::template_fitting`]).
//!
//! # Graph
//! `#N` nodes at geodesic farthest points of the template (shortest paths along the edges,
//! so two legs that touch in space do not share nodes), rest positions `g_j`. Vertex `i` is
//! bound to its `K = 4` geodesically nearest nodes within twice the sampling radius, with
//! Sumner's weights `w_ij ∝ (1 − d_ij / d_max)²` (`d_max` the distance of the fifth nearest),
//! summing to 1. Nodes are neighbours when they share a vertex (Sumner §4.1).
//!
//! # Deformation and energy
//! Node `j` carries a rotation `R_j` and a translation `t_j`; vertex `v` goes to
//! `x(v) = Σ_j w_vj (R_j (v − g_j) + g_j + t_j)` (Sumner Eq. 1, with `A_j` a rotation). The
//! solve minimises, over every directed neighbour pair `(j, k)` and every target `(v_l, q_l,
//! c_l)`,
//!
//! ```text
//! E = Σ_(j,k) |R_j (g_k − g_j) + g_j + t_j − (g_k + t_k)|²   (E_reg, Sumner Eq. 3)
//!   + Σ_l c_l |x(v_l) − q_l|²                                (E_con / the data term)
//! ```
//!
//! Keeping `A_j` a rotation replaces Sumner's `E_rot` penalty by a constraint, which makes the
//! solve a local/global alternation (as in ARAP, Sorkine & Alexa 2007): with the rotations
//! fixed `E` is quadratic in the translations, with a matrix (`#N × #N`, three right-hand
//! sides) that does not depend on the rotations, so it is factorised once per target set;
//! with the translations fixed each `R_j` is the polar rotation of a 3 × 3 covariance. Both
//! terms are squared lengths: the weights `c_l` are dimensionless and the solve is
//! scale-free. A limb is a chain of nodes that turns as a whole, so a few markers bend it by
//! any angle without the shear of a linear (thin-plate) interpolation.

use crate::mesh::p;
use crate::{Error, Result, TriMesh, Vec3};
use faer::linalg::solvers::SolveCore;
use faer::sparse::linalg::solvers::{Llt, SymbolicLlt};
use faer::sparse::{SparseColMat, Triplet};
use faer::{Conj, Mat, Side};
use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;
use std::cmp::Ordering;
use std::collections::BinaryHeap;

/// Nodes bound to one vertex, at most.
const BINDINGS: usize = 4;

/// A deformation graph over a template mesh; see the module docs.
#[derive(Debug, Clone)]
pub struct DeformationGraph {
    /// Template vertex of each node, #N (farthest-point order).
    pub nodes: Vec<usize>,
    /// Rest node positions `g_j`, #N.
    rest_nodes: Vec<Vector3<f64>>,
    /// Rest template vertices, #V.
    rest: Vec<Vector3<f64>>,
    /// Node neighbours: node `j`'s are `nbr[nbr_offsets[j]..nbr_offsets[j + 1]]`.
    nbr_offsets: Vec<usize>,
    nbr: Vec<usize>,
    /// Vertex `i`'s `(node, weight)` bindings are `bind[bind_offsets[i]..bind_offsets[i + 1]]`.
    bind_offsets: Vec<usize>,
    bind: Vec<(usize, f64)>,
    /// The geodesic sampling radius: every vertex is this close to a node, along the edges.
    pub radius: f64,
}

/// Per-node rotations `R_j` and translations `t_j`, #N each; [`GraphPose::identity`] is the
/// rest pose.
#[derive(Debug, Clone, PartialEq)]
pub struct GraphPose {
    pub rotations: Vec<Matrix3<f64>>,
    pub translations: Vec<Vector3<f64>>,
}

impl GraphPose {
    pub fn identity(n_nodes: usize) -> Self {
        Self { rotations: vec![Matrix3::identity(); n_nodes], translations: vec![Vector3::zeros(); n_nodes] }
    }
}

/// A position target of the solve: template vertex `vertex` belongs at `point`, with weight
/// `weight` (relative to one directed graph edge of `E_reg`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Target {
    pub vertex: usize,
    pub point: Vec3,
    pub weight: f64,
}

#[derive(Clone, Copy, PartialEq)]
struct Item(f64, usize);
impl Eq for Item {}
impl PartialOrd for Item {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for Item {
    // A min-heap on the distance, ties by index.
    fn cmp(&self, other: &Self) -> Ordering {
        other.0.total_cmp(&self.0).then_with(|| other.1.cmp(&self.1))
    }
}

impl DeformationGraph {
    /// A graph of `n_nodes` nodes (more when the template has more connected components than
    /// that: every component gets one) over `mesh`. Deterministic: the first node is the
    /// vertex farthest from vertex 0, ties go to the lowest index.
    pub fn new(mesh: &TriMesh, n_nodes: usize) -> Result<Self> {
        let nv = mesh.n_vertices();
        if n_nodes < 1 || n_nodes > nv {
            return Err(Error::InvalidInput(format!("a deformation graph needs 1 to {nv} nodes (the vertex count), got {n_nodes}")));
        }
        let v = mesh.vertices();
        let adj = mesh.vertex_neighbours();
        let len = |a: usize, b: usize| (p(v, a) - p(v, b)).norm();
        // Farthest points, each new node relaxing only the vertices it is now nearest to.
        let mut dist = vec![f64::INFINITY; nv];
        let mut heap = BinaryHeap::new();
        let mut relax = |dist: &mut Vec<f64>, s: usize| {
            dist[s] = 0.0;
            heap.push(Item(0.0, s));
            while let Some(Item(d, i)) = heap.pop() {
                if d > dist[i] {
                    continue;
                }
                for &j in &adj[i] {
                    let nd = d + len(i, j);
                    if nd < dist[j] {
                        dist[j] = nd;
                        heap.push(Item(nd, j));
                    }
                }
            }
        };
        relax(&mut dist, 0);
        let mut nodes = Vec::with_capacity(n_nodes);
        let mut first = true;
        loop {
            let far = argmax(&dist);
            if nodes.len() >= n_nodes && dist[far].is_finite() {
                break;
            }
            if first {
                // Vertex 0 only seeded the search.
                dist.iter_mut().for_each(|d| *d = f64::INFINITY);
                first = false;
            }
            nodes.push(far);
            relax(&mut dist, far);
        }
        let radius = dist.iter().copied().fold(0.0, f64::max).max(f64::MIN_POSITIVE);
        // Each node's ball of twice the radius: (vertex, node, distance).
        let reach = 2.0 * radius;
        let near: Vec<Vec<(usize, f64)>> = nodes
            .par_iter()
            .map(|&s| {
                let mut d = std::collections::HashMap::new();
                let mut heap = BinaryHeap::new();
                d.insert(s, 0.0);
                heap.push(Item(0.0, s));
                let mut out = Vec::new();
                while let Some(Item(di, i)) = heap.pop() {
                    if di > d[&i] {
                        continue;
                    }
                    out.push((i, di));
                    for &j in &adj[i] {
                        let nd = di + len(i, j);
                        if nd <= reach && d.get(&j).is_none_or(|&x| nd < x) {
                            d.insert(j, nd);
                            heap.push(Item(nd, j));
                        }
                    }
                }
                out
            })
            .collect();
        let mut per_vertex: Vec<Vec<(f64, usize)>> = vec![Vec::new(); nv];
        for (j, list) in near.iter().enumerate() {
            for &(i, d) in list {
                per_vertex[i].push((d, j));
            }
        }
        let mut bind_offsets = Vec::with_capacity(nv + 1);
        let mut bind = Vec::with_capacity(nv * BINDINGS);
        bind_offsets.push(0);
        let mut pairs = Vec::new();
        for list in &mut per_vertex {
            list.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            let k = list.len().min(BINDINGS);
            let d_max = list.get(BINDINGS).map_or(reach, |x| x.0).max(f64::MIN_POSITIVE);
            let mut w: Vec<(usize, f64)> = list[..k].iter().map(|&(d, j)| (j, (1.0 - d / d_max).max(0.0).powi(2))).collect();
            let sum: f64 = w.iter().map(|x| x.1).sum();
            if sum > 0.0 {
                w.iter_mut().for_each(|x| x.1 /= sum);
                w.retain(|x| x.1 > 0.0);
            } else if let Some(first) = w.first().copied() {
                w = vec![(first.0, 1.0)];
            }
            for a in 0..w.len() {
                for b in 0..w.len() {
                    if a != b {
                        pairs.push((w[a].0, w[b].0));
                    }
                }
            }
            bind.extend_from_slice(&w);
            bind_offsets.push(bind.len());
        }
        pairs.sort_unstable();
        pairs.dedup();
        let n = nodes.len();
        let mut nbr_offsets = vec![0; n + 1];
        for &(a, _) in &pairs {
            nbr_offsets[a + 1] += 1;
        }
        for j in 0..n {
            nbr_offsets[j + 1] += nbr_offsets[j];
        }
        let nbr = pairs.iter().map(|x| x.1).collect();
        Ok(Self {
            rest_nodes: nodes.iter().map(|&j| p(v, j)).collect(),
            rest: (0..nv).map(|i| p(v, i)).collect(),
            nodes,
            nbr_offsets,
            nbr,
            bind_offsets,
            bind,
            radius,
        })
    }

    pub fn n_nodes(&self) -> usize {
        self.nodes.len()
    }

    /// The neighbours of node `j`.
    pub fn neighbours(&self, j: usize) -> &[usize] {
        &self.nbr[self.nbr_offsets[j]..self.nbr_offsets[j + 1]]
    }

    /// Vertex `i`'s `(node, weight)` bindings (weights sum to 1).
    pub fn bindings(&self, i: usize) -> &[(usize, f64)] {
        &self.bind[self.bind_offsets[i]..self.bind_offsets[i + 1]]
    }

    /// Where the graph in `pose` puts template vertex `i`.
    pub fn vertex(&self, pose: &GraphPose, i: usize) -> Vector3<f64> {
        let v = self.rest[i];
        self.bindings(i).iter().map(|&(j, w)| w * (pose.rotations[j] * (v - self.rest_nodes[j]) + self.rest_nodes[j] + pose.translations[j])).sum()
    }

    /// The deformed template, #V.
    pub fn apply(&self, pose: &GraphPose) -> Vec<Vec3> {
        (0..self.rest.len()).into_par_iter().with_min_len(1024).map(|i| self.vertex(pose, i).into()).collect()
    }

    /// Minimises `E` (module docs) over `pose` from its current value by at most `iterations`
    /// local/global steps, stopping once no node moves by more than `tolerance` times the
    /// sampling radius; returns the steps taken. Targets index template vertices (< #V) and
    /// have finite points and non-negative weights (checked: `InvalidInput`).
    pub fn solve(&self, pose: &mut GraphPose, targets: &[Target], iterations: usize, tolerance: f64) -> Result<usize> {
        let n = self.n_nodes();
        let nv = self.rest.len();
        if pose.rotations.len() != n || pose.translations.len() != n {
            return Err(Error::InvalidInput(format!("a graph pose of {} nodes for a graph of {n}", pose.rotations.len())));
        }
        if let Some(t) = targets.iter().find(|t| t.vertex >= nv || !(t.weight >= 0.0 && t.weight.is_finite()) || t.point.iter().any(|c| !c.is_finite())) {
            return Err(Error::InvalidInput(format!("a graph target of vertex {} (weight {}) is out of range or not finite", t.vertex, t.weight)));
        }
        // The translation system: the graph Laplacian of the directed pairs (each undirected
        // pair twice) plus Σ_l c_l w_l w_lᵀ, and a tiny ridge for nodes nothing pins.
        let mut trip = Vec::with_capacity(2 * self.nbr.len() + n + 16 * targets.len());
        for j in 0..n {
            for &k in self.neighbours(j) {
                trip.push(Triplet::new(j, j, 2.0));
                trip.push(Triplet::new(j, k, -2.0));
            }
            trip.push(Triplet::new(j, j, 1e-9));
        }
        for t in targets {
            for &(a, wa) in self.bindings(t.vertex) {
                for &(b, wb) in self.bindings(t.vertex) {
                    trip.push(Triplet::new(a, b, t.weight * wa * wb));
                }
            }
        }
        let a = SparseColMat::try_new_from_triplets(n, n, &trip).map_err(|e| Error::Numerical(format!("graph matrix assembly: {e:?}")))?;
        let symbolic = SymbolicLlt::try_new(a.symbolic(), Side::Lower).map_err(|e| Error::Numerical(format!("symbolic Cholesky of the graph matrix: {e:?}")))?;
        let llt = Llt::try_new_with_symbolic(symbolic, a.as_ref(), Side::Lower).map_err(|e| Error::Numerical(format!("Cholesky of the graph matrix: {e:?}")))?;
        let g = &self.rest_nodes;
        let mut steps = 0;
        for _ in 0..iterations {
            // Global: the translations for the current rotations.
            let mut rhs = Mat::<f64>::zeros(n, 3);
            for j in 0..n {
                for &k in self.neighbours(j) {
                    // Residual t_j − t_k + a_jk, a_jk = R_j e_jk − e_jk: pulls t_j by −a, t_k by +a.
                    let e = g[k] - g[j];
                    let aj = pose.rotations[j] * e - e;
                    for c in 0..3 {
                        rhs[(j, c)] -= aj[c];
                        rhs[(k, c)] += aj[c];
                    }
                }
            }
            for t in targets {
                let v = self.rest[t.vertex];
                let fixed: Vector3<f64> = self.bindings(t.vertex).iter().map(|&(j, w)| w * (pose.rotations[j] * (v - g[j]) + g[j])).sum();
                let b = Vector3::from(t.point) - fixed;
                for &(j, w) in self.bindings(t.vertex) {
                    for c in 0..3 {
                        rhs[(j, c)] += t.weight * w * b[c];
                    }
                }
            }
            llt.solve_in_place_with_conj(Conj::No, rhs.as_mut());
            let mut moved: f64 = 0.0;
            for j in 0..n {
                let t = Vector3::new(rhs[(j, 0)], rhs[(j, 1)], rhs[(j, 2)]);
                moved = moved.max((t - pose.translations[j]).norm());
                pose.translations[j] = t;
            }
            // Local: each rotation from its edges and its targets, the others held.
            let mut cov = vec![Matrix3::<f64>::zeros(); n];
            for (j, cj) in cov.iter_mut().enumerate() {
                for &k in self.neighbours(j) {
                    let d = g[k] + pose.translations[k] - g[j] - pose.translations[j];
                    *cj += d * (g[k] - g[j]).transpose();
                }
            }
            for t in targets {
                let v = self.rest[t.vertex];
                let x = self.vertex(pose, t.vertex);
                for &(j, w) in self.bindings(t.vertex) {
                    // What node j's rotated offset should be, the other terms held.
                    let u = v - g[j];
                    let own = w * (pose.rotations[j] * u);
                    let h = Vector3::from(t.point) - (x - own);
                    cov[j] += t.weight * w * h * u.transpose();
                }
            }
            let old_rot = std::mem::take(&mut pose.rotations);
            pose.rotations = cov.par_iter().zip(old_rot.par_iter()).map(|(s, old)| polar_rotation(s).unwrap_or(*old)).collect();
            // The rotations also move the vertices: count their change at the node's reach.
            for (new, old) in pose.rotations.iter().zip(&old_rot) {
                moved = moved.max((new - old).norm() * self.radius);
            }
            steps += 1;
            if moved <= tolerance * self.radius {
                break;
            }
        }
        if pose.translations.iter().any(|t| !t.iter().all(|c| c.is_finite())) {
            return Err(Error::Numerical("the deformation graph solve diverged".into()));
        }
        Ok(steps)
    }
}

/// The rotation nearest `s` (`U Vᵀ` of its SVD, the sign of the last axis fixed); `None` for
/// a (numerically) zero matrix, which says nothing about a rotation.
fn polar_rotation(s: &Matrix3<f64>) -> Option<Matrix3<f64>> {
    if !(s.norm() > 1e-300) {
        return None;
    }
    let svd = s.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let d = (u * v_t).determinant().signum();
    Some(u * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * v_t)
}

fn argmax(d: &[f64]) -> usize {
    let mut best = 0;
    for (i, &x) in d.iter().enumerate() {
        if x > d[best] {
            best = i;
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::template_fitting::tests::capsule;
    use nalgebra::{Rotation3, Unit};

    fn rms(a: &[Vec3], b: &[Vec3]) -> f64 {
        (a.iter().zip(b).map(|(u, v)| (Vector3::from(*u) - Vector3::from(*v)).norm_squared()).sum::<f64>() / a.len() as f64).sqrt()
    }

    #[test]
    fn the_graph_binds_every_vertex_and_is_deterministic() {
        let m = capsule(30, 12, 6.0, 0.5);
        let g = DeformationGraph::new(&m, 25).unwrap();
        assert_eq!(g.n_nodes(), 25);
        for i in 0..m.n_vertices() {
            let b = g.bindings(i);
            assert!(!b.is_empty() && b.len() <= BINDINGS);
            assert!((b.iter().map(|x| x.1).sum::<f64>() - 1.0).abs() < 1e-12);
        }
        for j in 0..g.n_nodes() {
            assert!(!g.neighbours(j).is_empty());
            assert!(g.neighbours(j).iter().all(|&k| g.neighbours(k).contains(&j)), "symmetric");
        }
        // The identity pose is the rest mesh.
        assert!(rms(&g.apply(&GraphPose::identity(25)), m.vertices()) < 1e-12);
        assert_eq!(DeformationGraph::new(&m, 25).unwrap().nodes, g.nodes);
        assert!(DeformationGraph::new(&m, 0).is_err() && DeformationGraph::new(&m, m.n_vertices() + 1).is_err());
    }

    #[test]
    fn a_rigid_motion_is_followed_exactly_from_four_markers() {
        let m = capsule(30, 12, 6.0, 0.5);
        let g = DeformationGraph::new(&m, 30).unwrap();
        let r = Rotation3::from_axis_angle(&Unit::new_normalize(Vector3::new(0.3, -1.0, 0.4)), 2.0);
        let motion = |q: &Vec3| -> Vec3 { (r * Vector3::from(*q) + Vector3::new(1.0, 2.0, -3.0)).into() };
        let truth: Vec<Vec3> = m.vertices().iter().map(motion).collect();
        let targets: Vec<Target> = [0, 100, 200, 300].iter().map(|&i| Target { vertex: i, point: truth[i], weight: 10.0 }).collect();
        let mut pose = GraphPose::identity(g.n_nodes());
        g.solve(&mut pose, &targets, 500, 1e-10).unwrap();
        let err = rms(&g.apply(&pose), &truth);
        assert!(err < 1e-6, "{err}");
    }

    #[test]
    fn a_limb_turned_by_ninety_degrees_is_followed_beyond_its_markers() {
        // A tube whose second half turns rigidly by 90° about a joint, three markers on each
        // half (none within 1.4 of the joint): beyond the markers both halves are rigid, and
        // the graph, whose nodes turn, keeps them so (a linear interpolation shears the
        // turned half). Where the joint is between the markers no marker says.
        let (len, joint) = (6.0, 3.0);
        let m = capsule(41, 12, len, 0.4);
        let turn = Rotation3::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2);
        let pose = |q: &Vec3| -> Vec3 {
            if q[0] <= joint {
                *q
            } else {
                (turn * (Vector3::from(*q) - Vector3::new(joint, 0.0, 0.0)) + Vector3::new(joint, 0.0, 0.0)).into()
            }
        };
        let truth: Vec<Vec3> = m.vertices().iter().map(pose).collect();
        let tip = m.n_vertices() - 1;
        // Rings 0, 10, 11 (x = 0, 1.5, 1.65) and 30, 40 and the tip (x = 4.5, 6, 6.4).
        let targets: Vec<Target> = [0, 123, 135, 363, 486, tip].iter().map(|&i| Target { vertex: i, point: truth[i], weight: 10.0 }).collect();
        let g = DeformationGraph::new(&m, 40).unwrap();
        let mut gp = GraphPose::identity(g.n_nodes());
        g.solve(&mut gp, &targets, 1000, 1e-9).unwrap();
        let x = g.apply(&gp);
        let beyond: Vec<usize> = (0..m.n_vertices()).filter(|&i| m.vertices()[i][0] < 1.5 || m.vertices()[i][0] > 4.5).collect();
        let rms_of = |a: &[Vec3]| (beyond.iter().map(|&i| (Vector3::from(a[i]) - Vector3::from(truth[i])).norm_squared()).sum::<f64>() / beyond.len() as f64).sqrt();
        let (err, before) = (rms_of(&x), rms_of(m.vertices()));
        assert!(err < 0.2 * before, "rigid parts: {err} of {before}");
    }

    #[test]
    fn bad_targets_are_refused() {
        let m = capsule(10, 8, 2.0, 0.5);
        let g = DeformationGraph::new(&m, 8).unwrap();
        let mut pose = GraphPose::identity(8);
        let bad = [Target { vertex: 10_000, point: [0.0; 3], weight: 1.0 }];
        assert!(g.solve(&mut pose, &bad, 3, 0.0).is_err());
        let bad = [Target { vertex: 0, point: [f64::NAN, 0.0, 0.0], weight: 1.0 }];
        assert!(g.solve(&mut pose, &bad, 3, 0.0).is_err());
        assert!(g.solve(&mut GraphPose::identity(3), &[], 3, 0.0).is_err());
    }
}
