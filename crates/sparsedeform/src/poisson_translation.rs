//! The Poisson translation solve of Feng, Kim & Yu 2008 (§4.3), used by Huang et al. §6.1.3:
//! given predicted bone rotations, find the bone translations whose skinned mesh best
//! matches the rotated rest-pose edges and the control points.
//!
//! # Energy
//! With LBS weights `w_vj` (`#V × #B`, sparse), rest positions `v^r`, bone rotations `R_j`
//! and translations `t_j`, the skinned position `p(v) = Σ_j w_vj (R_j v^r + t_j)` is linear in
//! `t`. Over the rest edges `e = (a, b)` (`#E`) and the control vertices `k` (`#K`, targets
//! `c_k`):
//!
//! ```text
//! E(t) = Σ_e |p(a) − p(b) − R̃_e (a^r − b^r)|²  +  β (#E/#K) Σ_k |p(k) − c_k|²
//! ```
//!
//! Writing `p = a(R) + W t` with `a_v = Σ_j w_vj R_j v^r`, the minimiser solves, for x, y and z
//! alike, `N t = Σ_e (w_a − w_b) (R̃_e d_e − (a_a − a_b)) + β′ Σ_k w_k (c_k − a_k)` with
//! `d_e = a^r − b^r` and the normal matrix
//!
//! ```text
//! N = Σ_e (w_a − w_b)(w_a − w_b)ᵀ + β′ Σ_k w_k w_kᵀ + ε        (#B × #B, sparse)
//! ```
//! with `β′ = β·#E/#K`.
//!
//! which depends only on the weights, edges, control indices and β: it is factorised once
//! (sparse Cholesky, faer: `N` couples only bones that share a vertex) in [`PoissonTranslation::new`]. `ε` is a Tikhonov term: the mean
//! diagonal for bones that no edge and no control constrains (their translation is then 0);
//! only when `N` is still singular (bones with proportional weights everywhere) is
//! `1e-12` (then `1e-9`, `1e-6`) of the mean diagonal added for every bone. This is the
//! paper's `t = P f`.
//!
//! # Edge rotation `R̃_e`
//! Feng et al. use the predicted deformation gradients of the edge's triangles; we use the
//! normalised quaternion blend of the bone rotations with the weights of the edge's midpoint,
//! `½(w_a + w_b)` (sign-aligned to the bone with the largest weight, as in
//! [`crate::quaternion::blend`]). It is the rotation LBS itself predicts there, needs no
//! triangles, and, unlike a linear blend of matrices, does not shrink edges where bones
//! disagree.
//!
//! # Per-frame cost
//! `#B` matrix→quaternion conversions, `O(#V · nnz/vertex)` for `a`, `O(#E · nnz/edge)` for the
//! right-hand side (parallel over fixed edge chunks, summed in a fixed order: deterministic),
//! and one sparse triangular solve pair with 3 right-hand sides, `O(nnz(L))`.

use crate::{Error, Result, Vec3};
use faer::linalg::solvers::SolveCore;
use faer::sparse::linalg::solvers::{Llt as SparseLlt, SymbolicLlt};
use faer::sparse::{SparseColMat, Triplet};
use faer::{Mat, Side};
use nalgebra::{Matrix3, Quaternion, Rotation3, UnitQuaternion, Vector3};
use rayon::prelude::*;

/// Edges per parallel chunk of the right-hand side; fixed so that sums are reproducible.
const EDGE_CHUNK: usize = 8192;

/// A sparse row of `(bone, coefficient)` pairs in compressed form.
#[derive(Debug, Clone, Default)]
struct SparseRows {
    /// Row `r` is `bone[offsets[r]..offsets[r + 1]]`, `value[..]`.
    offsets: Vec<usize>,
    bone: Vec<usize>,
    value: Vec<f64>,
}

impl SparseRows {
    fn row(&self, r: usize) -> (&[usize], &[f64]) {
        let (s, e) = (self.offsets[r], self.offsets[r + 1]);
        (&self.bone[s..e], &self.value[s..e])
    }

    fn push(&mut self, entries: &[(usize, f64)]) {
        for &(b, v) in entries {
            self.bone.push(b);
            self.value.push(v);
        }
        self.offsets.push(self.bone.len());
    }
}

/// The factorised translation solve for one rig and control layout.
pub struct PoissonTranslation {
    /// `#B`.
    n_bones: usize,
    /// Rest positions, `#V`.
    rest: Vec<Vector3<f64>>,
    /// LBS weights, one sparse row per vertex (`#V` rows).
    weights: SparseRows,
    /// Rest edges `(a, b)`, `#E`.
    edges: Vec<[usize; 2]>,
    /// `w_a − w_b` per edge, merged by bone (`#E` rows).
    edge_diff: SparseRows,
    /// Control vertex indices, `#K`.
    controls: Vec<usize>,
    /// `β`, as given.
    beta: f64,
    /// `β·#E/#K`: the weight of one control residual (see [`PoissonTranslation::new`]).
    control_weight: f64,
    /// `γ·s`: the weight of the translation prior (0: none), `s` the mean diagonal of `N`.
    prior_scale: f64,
    /// Cholesky factor of `N`.
    llt: SparseLlt<usize, f64>,
}

impl PoissonTranslation {
    /// Builds and factorises the normal matrix.
    ///
    /// * `rest`: rest positions, `#V`.
    /// * `edges`: rest-mesh edges `(a, b)`, `#E` (e.g. [`crate::TriMesh::edges`]).
    /// * `weights`: per vertex its `(bone, weight)` pairs (typically ≤ 8, rows summing to 1), `#V`.
    /// * `n_bones`: `#B`; every bone index must be below it.
    /// * `controls`: control vertex indices, `#K ≥ 1` (they fix the global translation).
    /// * `beta`: `β > 0`, the weight of the control term, relative: the energy is
    ///   `mean_e |edge residual|² + β mean_k |control residual|²`, i.e. each control
    ///   residual weighs `β·#E/#K` edge residuals, so one `β` means the same on a coarse
    ///   or a fine mesh with few or many control points (3: keyframes, follows the controls
    ///   closely; 0.3: noisy capture).
    /// * `prior_weight`: `γ ≥ 0`, the weight of a prior `γ s Σ_j |t_j − t̂_j|²` towards
    ///   predicted translations `t̂` (relative to `s`, the mean diagonal of `N`); 0 for the
    ///   paper's solve. See [`PoissonTranslation::solve`].
    pub fn new<W: AsRef<[(usize, f64)]>>(
        rest: &[Vec3],
        edges: &[[usize; 2]],
        weights: &[W],
        n_bones: usize,
        controls: &[usize],
        beta: f64,
        prior_weight: f64,
    ) -> Result<Self> {
        if !(prior_weight >= 0.0 && prior_weight.is_finite()) {
            return Err(Error::InvalidInput(format!("the translation prior weight must be finite and non-negative, got {prior_weight}")));
        }
        let nv = rest.len();
        crate::mesh::validate_points("rest vertex", rest)?;
        if weights.len() != nv {
            return Err(Error::ShapeMismatch { what: "LBS weight rows (one per vertex)", expected: nv, got: weights.len() });
        }
        if n_bones == 0 {
            return Err(Error::InvalidInput("the translation solve needs at least one bone".into()));
        }
        if !(beta > 0.0 && beta.is_finite()) {
            return Err(Error::InvalidInput(format!("the control weight β must be positive and finite, got {beta}")));
        }
        if controls.is_empty() {
            return Err(Error::InvalidInput("the translation solve needs at least one control vertex to fix the global translation".into()));
        }
        if let Some(&index) = controls.iter().find(|&&k| k >= nv) {
            return Err(Error::IndexOutOfRange { what: "control vertex", index, len: nv });
        }
        for e in edges {
            if let Some(&index) = e.iter().find(|&&v| v >= nv) {
                return Err(Error::IndexOutOfRange { what: "edge vertex", index, len: nv });
            }
        }
        let control_weight = beta * edges.len().max(1) as f64 / controls.len() as f64;
        let mut w = SparseRows { offsets: vec![0], ..Default::default() };
        let mut buf: Vec<(usize, f64)> = Vec::new();
        for (v, row) in weights.iter().enumerate() {
            buf.clear();
            for &(b, x) in row.as_ref() {
                if b >= n_bones {
                    return Err(Error::IndexOutOfRange { what: "bone (in LBS weights)", index: b, len: n_bones });
                }
                if !x.is_finite() {
                    return Err(Error::NonFinite { what: "LBS weight of vertex", index: v });
                }
                buf.push((b, x));
            }
            merge(&mut buf);
            w.push(&buf);
        }

        let mut edge_diff = SparseRows { offsets: vec![0], ..Default::default() };
        for &[a, b] in edges {
            let (ba, va) = w.row(a);
            let (bb, vb) = w.row(b);
            buf.clear();
            buf.extend(ba.iter().zip(va).map(|(&j, &x)| (j, x)));
            buf.extend(bb.iter().zip(vb).map(|(&j, &x)| (j, -x)));
            merge(&mut buf);
            edge_diff.push(&buf);
        }

        // N, lower triangle only (rows are sorted by bone, so p ≥ q means bone_p ≥ bone_q).
        let mut n = Mat::<f64>::zeros(n_bones, n_bones);
        let mut add_outer = |bones: &[usize], vals: &[f64], scale: f64| {
            for p in 0..bones.len() {
                for q in 0..=p {
                    n[(bones[p], bones[q])] += scale * vals[p] * vals[q];
                }
            }
        };
        for e in 0..edges.len() {
            let (bs, vs) = edge_diff.row(e);
            add_outer(bs, vs, 1.0);
        }
        for &k in controls {
            let (bs, vs) = w.row(k);
            add_outer(bs, vs, control_weight);
        }
        let diag: Vec<f64> = (0..n_bones).map(|j| n[(j, j)]).collect();
        let max_diag = diag.iter().cloned().fold(0.0, f64::max);
        if max_diag <= 0.0 {
            return Err(Error::InvalidInput("no edge or control vertex carries any bone weight".into()));
        }
        let constrained: Vec<f64> = diag.iter().cloned().filter(|&d| d > 1e-12 * max_diag).collect();
        let mean_diag = constrained.iter().sum::<f64>() / constrained.len() as f64;
        let prior_scale = prior_weight * mean_diag;
        for (j, &d) in diag.iter().enumerate() {
            n[(j, j)] += prior_scale;
            if d <= 1e-12 * max_diag {
                n[(j, j)] += mean_diag;
            }
        }
        // Weight patterns that leave a combination of bones unconstrained (two bones with
        // proportional weights everywhere, say) make N singular: regularise only then, so
        // that well-posed rigs are solved exactly.
        // N couples only bones that share a vertex, so it is very sparse; a sparse Cholesky
        // makes the per-frame solve cost O(nnz(L)) instead of O(#B²).
        let sparse = |shift: f64| -> Result<SparseColMat<usize, f64>> {
            let mut trip = Vec::new();
            for j in 0..n_bones {
                for i in j..n_bones {
                    let v = n[(i, j)] + if i == j { shift } else { 0.0 };
                    if v != 0.0 {
                        trip.push(Triplet::new(i, j, v));
                    }
                }
            }
            SparseColMat::try_new_from_triplets(n_bones, n_bones, &trip)
                .map_err(|e| Error::Numerical(format!("translation normal matrix assembly: {e:?}")))
        };
        let factor = |m: &SparseColMat<usize, f64>| -> Result<std::result::Result<SparseLlt<usize, f64>, String>> {
            let symbolic = SymbolicLlt::try_new(m.symbolic(), Side::Lower)
                .map_err(|e| Error::Numerical(format!("symbolic Cholesky of the translation normal matrix: {e:?}")))?;
            Ok(SparseLlt::try_new_with_symbolic(symbolic, m.as_ref(), Side::Lower).map_err(|e| format!("{e:?}")))
        };
        let mut llt = factor(&sparse(0.0)?)?;
        for eps in [1e-12, 1e-9, 1e-6] {
            if llt.is_ok() {
                break;
            }
            llt = factor(&sparse(eps * mean_diag)?)?;
        }
        let llt = llt.map_err(|e| Error::Numerical(format!("Cholesky of the translation normal matrix: {e}")))?;
        Ok(Self {
            n_bones,
            rest: rest.iter().map(|&q| Vector3::from(q)).collect(),
            weights: w,
            edges: edges.to_vec(),
            edge_diff,
            controls: controls.to_vec(),
            beta,
            control_weight,
            prior_scale,
            llt,
        })
    }

    /// `#B`.
    pub fn n_bones(&self) -> usize {
        self.n_bones
    }

    /// `#K`.
    pub fn n_controls(&self) -> usize {
        self.controls.len()
    }

    /// `β`.
    pub fn beta(&self) -> f64 {
        self.beta
    }

    /// Bone translations `t_j` (`#B`) for the bone rotations `rotations` (`#B`, world_from_rest,
    /// about the rest-pose origin) and control targets `controls_pos` (`#K`, in the order of
    /// the control indices given to [`PoissonTranslation::new`]). `prior`: predicted
    /// translations `t̂` (`#B`), required exactly when the solve was built with `γ > 0`.
    ///
    /// Why a prior: at a joint, LBS's own edge `a_a − a_b` differs from the blended-rotation
    /// edge `R̃_e d_e` (skin stretches there, rotations cannot), and the least-squares
    /// translations compensate joint by joint, drifting along long chains of bones. A
    /// prior towards regressed translations anchors every bone.
    ///
    /// `rest_edges`: replaces the rest edge vectors `d_e = a^r − b^r` (#E, in the order of
    /// the edges given to [`PoissonTranslation::new`]) by other rest-frame edge vectors, e.g.
    /// predicted stretched edges; `R̃_e` still rotates them. `None`: the rest edges.
    pub fn solve(
        &self,
        rotations: &[Matrix3<f64>],
        controls_pos: &[Vec3],
        prior: Option<&[Vector3<f64>]>,
        rest_edges: Option<&[Vector3<f64>]>,
    ) -> Result<Vec<Vector3<f64>>> {
        if let Some(d) = rest_edges {
            if d.len() != self.edges.len() {
                return Err(Error::ShapeMismatch { what: "rest edge vectors", expected: self.edges.len(), got: d.len() });
            }
        }
        match (prior, self.prior_scale > 0.0) {
            (Some(p), true) if p.len() != self.n_bones => {
                return Err(Error::ShapeMismatch { what: "translation prior", expected: self.n_bones, got: p.len() })
            }
            (Some(_), false) => return Err(Error::InvalidInput("a translation prior was given to a solve built without one (γ = 0)".into())),
            (None, true) => return Err(Error::InvalidInput("this translation solve needs a prior (γ > 0)".into())),
            _ => {}
        }
        if let Some(index) = prior.and_then(|p| p.iter().position(|t| t.iter().any(|x| !x.is_finite()))) {
            return Err(Error::NonFinite { what: "translation prior", index });
        }
        if rotations.len() != self.n_bones {
            return Err(Error::ShapeMismatch { what: "bone rotations", expected: self.n_bones, got: rotations.len() });
        }
        if controls_pos.len() != self.controls.len() {
            return Err(Error::ShapeMismatch { what: "control positions", expected: self.controls.len(), got: controls_pos.len() });
        }
        if let Some(index) = rotations.iter().position(|r| r.iter().any(|x| !x.is_finite())) {
            return Err(Error::NonFinite { what: "bone rotation", index });
        }
        crate::mesh::validate_points("control position", controls_pos)?;
        let nb = self.n_bones;
        let quats = unit_quaternions(rotations);
        // a_v = Σ_j w_vj R_j v^r, and the vertex's blended (unnormalised) quaternion.
        let (a, vq): (Vec<Vector3<f64>>, Vec<Quaternion<f64>>) = (0..self.rest.len())
            .into_par_iter()
            .with_min_len(4096)
            .map(|v| {
                let (bs, ws) = self.weights.row(v);
                let mut m = Matrix3::zeros();
                for (&j, &x) in bs.iter().zip(ws) {
                    m += rotations[j] * x;
                }
                (m * self.rest[v], blend_row(bs, ws, &quats))
            })
            .unzip();

        // Right-hand side, #B × 3, from fixed edge chunks summed in order.
        let partials: Vec<Vec<f64>> = (0..self.edges.len().div_ceil(EDGE_CHUNK))
            .into_par_iter()
            .map(|chunk| {
                let mut b = vec![0.0; 3 * nb];
                let end = ((chunk + 1) * EDGE_CHUNK).min(self.edges.len());
                for e in chunk * EDGE_CHUNK..end {
                    let [va, vb] = self.edges[e];
                    let d = rest_edges.map_or_else(|| self.rest[va] - self.rest[vb], |d| d[e]);
                    let target = edge_rotation(&vq[va], &vq[vb]).transform_vector(&d);
                    let r = target - (a[va] - a[vb]);
                    let (bs, cs) = self.edge_diff.row(e);
                    for (&j, &c) in bs.iter().zip(cs) {
                        b[3 * j] += c * r.x;
                        b[3 * j + 1] += c * r.y;
                        b[3 * j + 2] += c * r.z;
                    }
                }
                b
            })
            .collect();
        let mut rhs = Mat::<f64>::zeros(nb, 3);
        for part in &partials {
            for j in 0..nb {
                for c in 0..3 {
                    rhs[(j, c)] += part[3 * j + c];
                }
            }
        }
        for (&k, c) in self.controls.iter().zip(controls_pos) {
            let r = (Vector3::from(*c) - a[k]) * self.control_weight;
            let (bs, ws) = self.weights.row(k);
            for (&j, &x) in bs.iter().zip(ws) {
                for d in 0..3 {
                    rhs[(j, d)] += x * r[d];
                }
            }
        }
        if let Some(p) = prior {
            for (j, t) in p.iter().enumerate() {
                for d in 0..3 {
                    rhs[(j, d)] += self.prior_scale * t[d];
                }
            }
        }
        self.llt.solve_in_place_with_conj(faer::Conj::No, rhs.as_mut());
        Ok((0..nb).map(|j| Vector3::new(rhs[(j, 0)], rhs[(j, 1)], rhs[(j, 2)])).collect())
    }

    /// The rest edges `(a, b)`, #E, in the order `solve`'s `rest_edges` uses.
    pub fn edges(&self) -> &[[usize; 2]] {
        &self.edges
    }

    /// `R̃_e` of every edge (#E) for bone rotations `rotations` (#B), as [`Self::solve`] uses it.
    pub fn edge_rotations(&self, rotations: &[Matrix3<f64>]) -> Vec<UnitQuaternion<f64>> {
        let quats = unit_quaternions(rotations);
        let vq: Vec<Quaternion<f64>> = (0..self.rest.len())
            .into_par_iter()
            .with_min_len(4096)
            .map(|v| {
                let (bs, ws) = self.weights.row(v);
                blend_row(bs, ws, &quats)
            })
            .collect();
        self.edges.par_iter().with_min_len(4096).map(|&[a, b]| edge_rotation(&vq[a], &vq[b])).collect()
    }
}

fn unit_quaternions(rotations: &[Matrix3<f64>]) -> Vec<Quaternion<f64>> {
    rotations.iter().map(|r| UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(*r)).into_inner()).collect()
}

/// `Σ_j w_j q_j` over one vertex's bones, each `q_j` sign-aligned to the largest-weight
/// bone's; zero for a vertex no bone influences.
fn blend_row(bones: &[usize], weights: &[f64], quats: &[Quaternion<f64>]) -> Quaternion<f64> {
    let Some(anchor) = (0..bones.len()).max_by(|&p, &q| weights[p].total_cmp(&weights[q]).then(q.cmp(&p))) else {
        return Quaternion::new(0.0, 0.0, 0.0, 0.0);
    };
    let reference = quats[bones[anchor]];
    let mut sum = Quaternion::new(0.0, 0.0, 0.0, 0.0);
    for (&j, &x) in bones.iter().zip(weights) {
        let q = quats[j];
        sum += if q.coords.dot(&reference.coords) < 0.0 { q * -x } else { q * x };
    }
    sum
}

/// `R̃_e`: the normalised, sign-aligned sum of the edge's two vertex blends — the quaternion
/// blend with the midpoint weights `½(w_a + w_b)`, computed per vertex once instead of per
/// edge; identity for an edge that no bone influences.
fn edge_rotation(qa: &Quaternion<f64>, qb: &Quaternion<f64>) -> UnitQuaternion<f64> {
    let sum = if qa.coords.dot(&qb.coords) < 0.0 { qa - qb } else { qa + qb };
    let norm = sum.norm();
    if norm > 0.0 {
        UnitQuaternion::new_unchecked(sum / norm)
    } else {
        UnitQuaternion::identity()
    }
}

/// Sorts `(bone, value)` pairs by bone, sums repeats and drops exact zeros.
fn merge(entries: &mut Vec<(usize, f64)>) {
    entries.sort_by_key(|&(b, _)| b);
    let mut out = 0;
    for i in 0..entries.len() {
        if out > 0 && entries[out - 1].0 == entries[i].0 {
            entries[out - 1].1 += entries[i].1;
        } else {
            entries[out] = entries[i];
            out += 1;
        }
    }
    entries.truncate(out);
    entries.retain(|&(_, v)| v != 0.0);
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lcg(seed: &mut u64) -> f64 {
        *seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((*seed >> 11) as f64) / ((1u64 << 53) as f64) * 2.0 - 1.0
    }

    /// A bumpy `m × m` grid over [0, 1]², its edges, and `bx × bx` bones with weights on the
    /// `k` nearest bone centres (Gaussian falloff, rows summing to 1).
    struct Rig {
        rest: Vec<Vec3>,
        edges: Vec<[usize; 2]>,
        weights: Vec<Vec<(usize, f64)>>,
        n_bones: usize,
    }

    fn grid_rig(m: usize, bx: usize, k: usize) -> Rig {
        let mut rest = Vec::with_capacity(m * m);
        for i in 0..m {
            for j in 0..m {
                let (x, y) = (i as f64 / (m - 1) as f64, j as f64 / (m - 1) as f64);
                rest.push([x, y, 0.1 * (6.0 * x).sin() * (4.0 * y).cos()]);
            }
        }
        let mut faces = Vec::new();
        for i in 0..m - 1 {
            for j in 0..m - 1 {
                let v = i * m + j;
                faces.push([v, v + m, v + 1]);
                faces.push([v + 1, v + m, v + m + 1]);
            }
        }
        let edges = crate::mesh::edges(&faces);
        let centres: Vec<[f64; 2]> =
            (0..bx * bx).map(|b| [((b / bx) as f64 + 0.5) / bx as f64, ((b % bx) as f64 + 0.5) / bx as f64]).collect();
        let h = 1.0 / bx as f64;
        let weights = rest
            .iter()
            .map(|p| {
                let mut best: Vec<(f64, usize)> = Vec::with_capacity(k + 1);
                for (b, c) in centres.iter().enumerate() {
                    let d2 = (p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2);
                    if best.len() < k || d2 < best[k - 1].0 {
                        let at = best.partition_point(|&(e, _)| e <= d2);
                        best.insert(at, (d2, b));
                        best.truncate(k);
                    }
                }
                let raw: Vec<(usize, f64)> = best.iter().map(|&(d2, b)| (b, (-d2 / (h * h)).exp())).collect();
                let s: f64 = raw.iter().map(|x| x.1).sum();
                raw.into_iter().map(|(b, x)| (b, x / s)).collect()
            })
            .collect();
        Rig { rest, edges, weights, n_bones: bx * bx }
    }

    fn skinned(rig: &Rig, rot: &[Matrix3<f64>], t: &[Vector3<f64>]) -> Vec<Vector3<f64>> {
        rig.rest
            .iter()
            .zip(&rig.weights)
            .map(|(p, w)| w.iter().map(|&(j, x)| (rot[j] * Vector3::from(*p) + t[j]) * x).sum())
            .collect()
    }

    fn controls(nv: usize, k: usize) -> Vec<usize> {
        (0..k).map(|i| (i * 7919 + 13) % nv).collect()
    }

    #[test]
    fn rigid_motion_is_recovered_exactly() {
        for &(m, bx) in &[(12usize, 3usize), (20, 5)] {
            let rig = grid_rig(m, bx, 4);
            let ctrl = controls(rig.rest.len(), 6);
            let r = Rotation3::from_euler_angles(0.4, -1.1, 2.3).into_inner();
            let t = Vector3::new(0.3, -2.0, 5.0);
            let moved: Vec<Vec3> = rig.rest.iter().map(|p| (r * Vector3::from(*p) + t).into()).collect();
            for &beta in &[1e-3, 1.0, 1e3] {
                let solver = PoissonTranslation::new(&rig.rest, &rig.edges, &rig.weights, rig.n_bones, &ctrl, beta, 0.0).unwrap();
                let c: Vec<Vec3> = ctrl.iter().map(|&k| moved[k]).collect();
                let rots = vec![r; rig.n_bones];
                let ts = solver.solve(&rots, &c, None, None).unwrap();
                for tj in &ts {
                    assert!((tj - t).norm() < 1e-9, "m {m} β {beta}: {tj:?}");
                }
                let p = skinned(&rig, &rots, &ts);
                for (q, mv) in p.iter().zip(&moved) {
                    assert!((q - Vector3::from(*mv)).norm() < 1e-9);
                }
            }
        }
    }

    #[test]
    fn larger_beta_tightens_the_control_fit() {
        let rig = grid_rig(16, 4, 4);
        let ctrl = controls(rig.rest.len(), 10);
        let mut seed = 42;
        let rots: Vec<Matrix3<f64>> = (0..rig.n_bones)
            .map(|_| Rotation3::from_euler_angles(0.3 * lcg(&mut seed), 0.3 * lcg(&mut seed), 0.3 * lcg(&mut seed)).into_inner())
            .collect();
        let c: Vec<Vec3> = ctrl
            .iter()
            .map(|&k| {
                let p = rig.rest[k];
                [p[0] + 0.2 * lcg(&mut seed), p[1] + 0.2 * lcg(&mut seed), p[2] + 0.2 * lcg(&mut seed) + 0.5]
            })
            .collect();
        let mut last = f64::INFINITY;
        let mut first = None;
        for &beta in &[1e-3, 1e-1, 1.0, 10.0, 1e3] {
            let solver = PoissonTranslation::new(&rig.rest, &rig.edges, &rig.weights, rig.n_bones, &ctrl, beta, 0.0).unwrap();
            let ts = solver.solve(&rots, &c, None, None).unwrap();
            let p = skinned(&rig, &rots, &ts);
            let err: f64 = ctrl.iter().zip(&c).map(|(&k, ck)| (p[k] - Vector3::from(*ck)).norm_squared()).sum();
            assert!(err <= last * (1.0 + 1e-9), "β {beta}: {err} after {last}");
            last = err;
            first.get_or_insert(err);
        }
        // Not to zero: nearby controls with unrelated random targets are not all reachable.
        assert!(last < 0.2 * first.unwrap(), "{last} vs {first:?}");
    }

    #[test]
    fn unconstrained_bone_gets_zero_translation() {
        let rig = grid_rig(10, 3, 4);
        let ctrl = controls(rig.rest.len(), 4);
        // Bone 9 exists but no vertex uses it.
        let solver = PoissonTranslation::new(&rig.rest, &rig.edges, &rig.weights, 10, &ctrl, 1.0, 0.0).unwrap();
        let t = Vector3::new(1.0, 2.0, 3.0);
        let c: Vec<Vec3> = ctrl.iter().map(|&k| (Vector3::from(rig.rest[k]) + t).into()).collect();
        let ts = solver.solve(&vec![Matrix3::identity(); 10], &c, None, None).unwrap();
        assert!(ts[9].norm() < 1e-12);
        assert!(ts[..9].iter().all(|tj| (tj - t).norm() < 1e-9));
    }

    #[test]
    fn bad_input_is_an_error() {
        let rig = grid_rig(6, 2, 2);
        let ctrl = controls(rig.rest.len(), 3);
        let s = PoissonTranslation::new(&rig.rest, &rig.edges, &rig.weights, rig.n_bones, &ctrl, 1.0, 0.0).unwrap();
        let c = vec![[0.0; 3]; 3];
        assert!(matches!(s.solve(&vec![Matrix3::identity(); 3], &c, None, None), Err(Error::ShapeMismatch { what: "bone rotations", .. })));
        assert!(matches!(s.solve(&vec![Matrix3::identity(); 4], &c[..2], None, None), Err(Error::ShapeMismatch { .. })));
        let new = |nb: usize, ctrl: &[usize], beta: f64| PoissonTranslation::new(&rig.rest, &rig.edges, &rig.weights, nb, ctrl, beta, 0.0);
        assert!(matches!(new(3, &ctrl, 1.0), Err(Error::IndexOutOfRange { .. })));
        assert!(new(4, &[], 1.0).is_err());
        assert!(new(4, &ctrl, 0.0).is_err());
        assert!(matches!(new(4, &[1000], 1.0), Err(Error::IndexOutOfRange { .. })));
        assert!(matches!(
            PoissonTranslation::new(&rig.rest, &rig.edges, &rig.weights[1..], 4, &ctrl, 1.0, 0.0),
            Err(Error::ShapeMismatch { .. })
        ));
    }

    #[test]
    #[ignore]
    fn timing_1400_bones_50k_vertices() {
        let t0 = std::time::Instant::now();
        let rig = grid_rig(224, 37, 8); // 50176 vertices, 1369 bones
        let ctrl = controls(rig.rest.len(), 50);
        let t_rig = t0.elapsed().as_secs_f64();
        let t0 = std::time::Instant::now();
        let solver = PoissonTranslation::new(&rig.rest, &rig.edges, &rig.weights, rig.n_bones, &ctrl, 1.0, 0.0).unwrap();
        let t_new = t0.elapsed().as_secs_f64();
        let mut seed = 1;
        let rots: Vec<Matrix3<f64>> = (0..rig.n_bones)
            .map(|_| Rotation3::from_euler_angles(0.2 * lcg(&mut seed), 0.2 * lcg(&mut seed), 0.2 * lcg(&mut seed)).into_inner())
            .collect();
        let c: Vec<Vec3> = ctrl.iter().map(|&k| rig.rest[k]).collect();
        let reps = 20;
        let t0 = std::time::Instant::now();
        let mut acc = 0.0;
        for _ in 0..reps {
            acc += solver.solve(&rots, &c, None, None).unwrap()[0].x;
        }
        let t_solve = t0.elapsed().as_secs_f64() / reps as f64;
        println!(
            "Poisson translation #B={} #V={} #E={}: rig {t_rig:.2} s, new {:.1} ms, solve {:.2} ms (acc {acc:.3}, threads {})",
            rig.n_bones,
            rig.rest.len(),
            rig.edges.len(),
            t_new * 1e3,
            t_solve * 1e3,
            rayon::current_num_threads()
        );
    }

    #[test]
    fn a_strong_prior_returns_the_prior_and_mismatches_are_errors() {
        let rig = grid_rig(12, 3, 4);
        let ctrl = [0, 143];
        let c: Vec<Vec3> = ctrl.iter().map(|&k| rig.rest[k]).collect();
        let rots = vec![Matrix3::identity(); rig.n_bones];
        let prior: Vec<Vector3<f64>> = (0..rig.n_bones).map(|j| Vector3::new(j as f64, 1.0, -2.0)).collect();
        let strong = PoissonTranslation::new(&rig.rest, &rig.edges, &rig.weights, rig.n_bones, &ctrl, 1.0, 1e9).unwrap();
        let t = strong.solve(&rots, &c, Some(&prior), None).unwrap();
        for (a, b) in t.iter().zip(&prior) {
            assert!((a - b).norm() < 1e-6, "{a} vs {b}");
        }
        assert!(strong.solve(&rots, &c, None, None).is_err());
        assert!(strong.solve(&rots, &c, Some(&prior[1..]), None).is_err());
        let plain = PoissonTranslation::new(&rig.rest, &rig.edges, &rig.weights, rig.n_bones, &ctrl, 1.0, 0.0).unwrap();
        assert!(plain.solve(&rots, &c, Some(&prior), None).is_err());
        assert!(PoissonTranslation::new(&rig.rest, &rig.edges, &rig.weights, rig.n_bones, &ctrl, 1.0, -1.0).is_err());
    }
}
