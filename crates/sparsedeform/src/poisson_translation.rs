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

use crate::edge_stretch::EdgeStretch;
use crate::{Error, Result, Vec3};
use faer::dyn_stack::{MemBuffer, MemStack};
use faer::sparse::linalg::cholesky::{factorize_symbolic_cholesky, CholeskySymbolicParams, SymbolicCholesky, SymbolicCholeskyRaw};
use faer::sparse::linalg::SupernodalThreshold;
use faer::sparse::{SparseColMat, Triplet};
use faer::{Mat, Side};
use nalgebra::{Matrix3, Quaternion, Rotation3, UnitQuaternion, Vector3};
use rayon::prelude::*;
use std::sync::Mutex;

/// Edges per parallel work item of the edge pass, in the solve's edge order (a multiple of 8,
/// the stretch blocks); fixed, so that the grouping of every sum does not depend on the
/// threads. 19 items for the hand's 151,296 edges; the vertices an item's edges touch (its
/// window, at most 3,443 of them there: 110 KB of quaternions and as many of sums) stay in L2.
const EDGE_CHUNK: usize = 8192;

/// Vertices per parallel work item of the vertex quaternion pass (a multiple of 4).
const FRAME_CHUNK: usize = 4096;

/// Edges whose rest-frame targets are made at once, into a buffer that stays in L1 (12 KiB).
const TARGET_BLOCK: usize = 512;

/// A sparse row of `(bone, coefficient)` pairs in compressed form.
#[derive(Debug, Clone, Default)]
struct SparseRows {
    /// Row `r` is `bone[offsets[r]..offsets[r + 1]]`, `value[..]`.
    offsets: Vec<usize>,
    bone: Vec<u32>,
    value: Vec<f64>,
}

impl SparseRows {
    #[inline]
    fn row(&self, r: usize) -> (&[u32], &[f64]) {
        let (s, e) = (self.offsets[r], self.offsets[r + 1]);
        (&self.bone[s..e], &self.value[s..e])
    }

    fn push(&mut self, entries: &[(usize, f64)]) {
        for &(b, v) in entries {
            self.bone.push(b as u32);
            self.value.push(v);
        }
        self.offsets.push(self.bone.len());
    }

    /// The transpose, `n_cols` rows (columns of `self` become rows, entries in row order).
    fn transpose(&self, n_cols: usize) -> SparseRows {
        let mut offsets = vec![0usize; n_cols + 1];
        for &b in &self.bone {
            offsets[b as usize + 1] += 1;
        }
        for j in 0..n_cols {
            offsets[j + 1] += offsets[j];
        }
        let mut next = offsets.clone();
        let (mut bone, mut value) = (vec![0u32; self.bone.len()], vec![0.0; self.bone.len()]);
        for r in 0..self.offsets.len() - 1 {
            let (bs, vs) = self.row(r);
            for (&b, &v) in bs.iter().zip(vs) {
                let at = &mut next[b as usize];
                bone[*at] = r as u32;
                value[*at] = v;
                *at += 1;
            }
        }
        SparseRows { offsets, bone, value }
    }
}

/// `G`, the skinned part of the right-hand side as a function of the bone rotations: per
/// bone `j` its `(k, G_jk)` pairs, `G_jk = Σ_e (w_aj − w_bj)(w_ak a^r − w_bk b^r) +
/// β′ Σ_k' w_k'j w_k'k k'^r` (3-vectors), so that `Σ_e (w_a − w_b)(a_a − a_b) + β′ Σ_k w_k a_k`
/// is `Σ_k R_k G_jk` in row `j`: no per-vertex `a_v` per frame.
#[derive(Debug, Clone, Default)]
struct RotationCoupling {
    /// Row `j` is `bone[offsets[j]..offsets[j + 1]]`, `g[..]`.
    offsets: Vec<usize>,
    bone: Vec<u32>,
    g: Vec<[f64; 3]>,
}

/// The aligned quaternion of one vertex, one half cache line: the edge pass reads it for
/// both ends of every edge.
#[derive(Debug, Clone, Copy, Default)]
#[repr(C, align(32))]
struct VertexFrame {
    /// Blended (unnormalised) quaternion, `[w, i, j, k]`.
    q: [f64; 4],
}

/// [`VertexFrame`] in `f32`, one 16-byte load: the fused stretch pass's eight `f32` lanes.
#[derive(Debug, Clone, Copy, Default)]
#[repr(C, align(16))]
struct VertexFrame32 {
    q: [f32; 4],
}

/// Four `f64` on a 32-byte boundary (a sum's x, y, z and 0, a quaternion): the per-frame
/// buffers of them are read and written a register at a time, and a Vec of `[f64; 4]` from
/// the allocator sits 16 bytes off, so that every other register would straddle a cache line.
#[derive(Debug, Clone, Copy, Default)]
#[repr(C, align(32))]
struct Aligned4([f64; 4]);

/// `v` as plain rows (the same layout: `repr(C)` of one `[f64; 4]`).
fn rows_of(v: &[Aligned4]) -> &[[f64; 4]] {
    // SAFETY: `Aligned4` is `repr(C)` around one `[f64; 4]` (size 32, stricter alignment).
    unsafe { std::slice::from_raw_parts(v.as_ptr() as *const [f64; 4], v.len()) }
}

/// [`rows_of`], mutably.
fn rows_of_mut(v: &mut [Aligned4]) -> &mut [[f64; 4]] {
    // SAFETY: as `rows_of`; the borrow is exclusive.
    unsafe { std::slice::from_raw_parts_mut(v.as_mut_ptr() as *mut [f64; 4], v.len()) }
}

/// Per-frame buffers, kept between solves: fresh multi-megabyte vectors cost a page fault
/// per 4 KiB on first touch, as much as the arithmetic that fills them.
#[derive(Default)]
struct Scratch {
    /// Per vertex (in the solve's order), #V; `frame32` instead for the fused `f32` pass.
    frame: Vec<VertexFrame>,
    frame32: Vec<VertexFrame32>,
    /// Per chunk of [`EDGE_CHUNK`] edges its part of `Σ_v w_v g_v`, #B each (xyz, 0).
    partial: Vec<Vec<Aligned4>>,
    /// Window sums `g_v` (xyz, 0), one buffer per running chunk, taken and put back: the
    /// buffers stay in the cache of the thread that used them last.
    windows: Mutex<Vec<Vec<Aligned4>>>,
}

/// The LBS weights of the per-frame passes, every row padded to `width` slots (a multiple of
/// 4; padding: weight 0 on the row's first bone, or bone 0), in groups of 4 vertices (in the
/// solve's order), slot-major, lane = vertex: slot `s` of vertex `p` is
/// `[(p / 4)·4·width + 4 s + p % 4]`. Four vertices' slot `s` are one register.
#[derive(Debug, Clone, Default)]
struct PaddedRows {
    width: usize,
    bone: Vec<u32>,
    weight: Vec<f64>,
}

impl PaddedRows {
    #[inline]
    fn at(&self, p: usize, s: usize) -> usize {
        (p / 4) * 4 * self.width + 4 * s + p % 4
    }
}

/// The factorised translation solve for one rig and control layout.
///
/// The per-frame passes run in their own order of vertices and edges (the *solve's order*):
/// vertices in [`crate::cuthill_mckee`] order, edges sorted by their ends' positions in it, so
/// that a run of edges touches a narrow window of vertices (cache-resident) and each vertex's
/// sum over its edges is accumulated in that window as the edges go by. Only the grouping of
/// sums depends on it; inputs and outputs keep the caller's order.
pub struct PoissonTranslation {
    /// `#B`.
    n_bones: usize,
    /// `#V`.
    n_vertices: usize,
    /// LBS weights, one sparse row per vertex (`#V` rows, the caller's order, sorted by bone,
    /// no zeros): construction and the control term.
    weights: SparseRows,
    /// The same weights in the solve's order, padded, for the per-frame passes.
    rows: PaddedRows,
    /// Per vertex (the solve's order) the bone of its largest weight, the sign reference of
    /// its quaternion blend; bone 0 for a vertex no bone influences (its weights are 0).
    anchor: Vec<u32>,
    /// Position of each vertex in the solve's order, #V (caller's index → position).
    vertex_position: Vec<u32>,
    /// Rest edges `(a, b)`, `#E`, the caller's order.
    edges: Vec<[usize; 2]>,
    /// Edge at each position of the solve's order, #E (position → caller's index).
    edge_order: Vec<u32>,
    /// A digest of `edge_order`, so that an [`EdgeStretch`] laid out in it can be checked.
    order_key: u64,
    /// The edges' ends as vertex positions, in the solve's order, #E.
    edge_ends: Vec<[u32; 2]>,
    /// The same relative to the first vertex of their chunk's window (`windows`), times 16
    /// (the byte offset of an `f32` quaternion; a window sum's is twice it), first ends and
    /// second ends apart, #E each: the fused pass's addresses, one load an end.
    local_a: Vec<u32>,
    local_b: Vec<u32>,
    /// Rest edge vectors `d_e = a^r − b^r`, in the solve's order, `#E`.
    rest_edges: Vec<[f64; 3]>,
    /// Per chunk of [`EDGE_CHUNK`] edges the positions its edges' ends span, `[first, len]`.
    windows: Vec<[u32; 2]>,
    /// Control vertex indices, `#K`.
    controls: Vec<usize>,
    /// The skinned term of the right-hand side, linear in the rotations (#B rows).
    coupling: RotationCoupling,
    /// `β`, as given.
    beta: f64,
    /// `β·#E/#K`: the weight of one control residual (see [`PoissonTranslation::new`]).
    control_weight: f64,
    /// `γ·s`: the weight of the translation prior (0: none), `s` the mean diagonal of `N`.
    prior_scale: f64,
    /// Cholesky factor of `N` (faer's simplicial factorisation, AMD order), solved per
    /// frame by our own pass over it ([`TriangularFactor`]).
    factor: TriangularFactor,
    /// Reused by [`Self::solve`]; a concurrent solve that finds it taken allocates its own.
    scratch: Mutex<Scratch>,
}

/// Marks an incidence entry whose vertex is the edge's second end `b` (sign −1).
const INCOMING: u32 = 1 << 31;

/// The FNV-1a digest of an order (the check that an edge-stretch model and a solve agree).
pub(crate) fn order_key(order: &[u32]) -> u64 {
    order.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &x| (h ^ x as u64).wrapping_mul(0x0000_0100_0000_01b3))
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
        // The per-frame pass stores bone, vertex and edge indices in 32 bits (edges: 31).
        if n_bones >= u32::MAX as usize || nv >= u32::MAX as usize || edges.len() >= INCOMING as usize {
            return Err(Error::InvalidInput(format!(
                "the translation solve supports fewer than 2³¹ edges and 2³² vertices or bones, got {} edges, {nv} vertices, {n_bones} bones",
                edges.len()
            )));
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
        // Ties go to the lowest bone, as in `crate::quaternion::blend`.
        let anchor_of: Vec<u32> = (0..nv)
            .map(|v| {
                let (bs, ws) = w.row(v);
                (0..bs.len()).max_by(|&p, &q| ws[p].total_cmp(&ws[q]).then(q.cmp(&p))).map_or(u32::MAX, |p| bs[p])
            })
            .collect();

        // N, lower triangle only (rows are sorted by bone, so p ≥ q means bone_p ≥ bone_q).
        let mut n = Mat::<f64>::zeros(n_bones, n_bones);
        let mut add_outer = |row: &[(usize, f64)], scale: f64| {
            for p in 0..row.len() {
                for q in 0..=p {
                    n[(row[p].0, row[q].0)] += scale * row[p].1 * row[q].1;
                }
            }
        };
        // Each edge's row of `w_a − w_b`, merged by bone.
        for &[a, b] in edges {
            let (ba, va) = w.row(a);
            let (bb, vb) = w.row(b);
            buf.clear();
            buf.extend(ba.iter().zip(va).map(|(&j, &x)| (j as usize, x)));
            buf.extend(bb.iter().zip(vb).map(|(&j, &x)| (j as usize, -x)));
            merge(&mut buf);
            add_outer(&buf, 1.0);
        }
        for &k in controls {
            let (bs, vs) = w.row(k);
            buf.clear();
            buf.extend(bs.iter().zip(vs).map(|(&j, &x)| (j as usize, x)));
            add_outer(&buf, control_weight);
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
        type Factor = (SymbolicCholesky<usize>, Vec<f64>);
        let factor = |m: &SparseColMat<usize, f64>| -> Result<std::result::Result<Factor, String>> {
            // Simplicial, the layout `TriangularFactor` reads (and faster to solve with three
            // right-hand sides than the supernodal one: 0.35 against 0.6 ms for the hand).
            let params = CholeskySymbolicParams { supernodal_flop_ratio_threshold: SupernodalThreshold::FORCE_SIMPLICIAL, ..Default::default() };
            let symbolic = factorize_symbolic_cholesky(m.symbolic(), Side::Lower, Default::default(), params)
                .map_err(|e| Error::Numerical(format!("symbolic Cholesky of the translation normal matrix: {e:?}")))?;
            let mut values = vec![0.0; symbolic.len_val()];
            let par = faer::get_global_parallelism();
            let mut buf = MemBuffer::new(symbolic.factorize_numeric_llt_scratch::<f64>(par, Default::default()));
            let info = symbolic
                .factorize_numeric_llt(&mut values, m.as_ref(), Side::Lower, Default::default(), par, MemStack::new(&mut buf), Default::default())
                .map(|_| ())
                .map_err(|e| format!("{e:?}"));
            Ok(info.map(|()| (symbolic, values)))
        };
        let mut llt = factor(&sparse(0.0)?)?;
        for eps in [1e-12, 1e-9, 1e-6] {
            if llt.is_ok() {
                break;
            }
            llt = factor(&sparse(eps * mean_diag)?)?;
        }
        let (llt_symbolic, llt_values) = llt.map_err(|e| Error::Numerical(format!("Cholesky of the translation normal matrix: {e}")))?;
        let factor = TriangularFactor::new(&llt_symbolic, &llt_values);

        let rest: Vec<Vector3<f64>> = rest.iter().map(|&q| Vector3::from(q)).collect();
        let layout = SolveOrder::new(nv, edges, &w, &anchor_of, n_bones);
        let mut incidence_offsets = vec![0usize; nv + 1];
        for &[a, b] in edges {
            incidence_offsets[a + 1] += 1;
            incidence_offsets[b + 1] += 1;
        }
        for v in 0..nv {
            incidence_offsets[v + 1] += incidence_offsets[v];
        }
        let mut next = incidence_offsets.clone();
        let mut incidence = vec![0u32; incidence_offsets[nv]];
        for (e, &[a, b]) in edges.iter().enumerate() {
            incidence[next[a]] = e as u32;
            next[a] += 1;
            incidence[next[b]] = e as u32 | INCOMING;
            next[b] += 1;
        }
        let bone_vertices = w.transpose(n_bones);
        let coupling = rotation_coupling(&w, &bone_vertices, &rest, edges, &incidence_offsets, &incidence, controls, control_weight, n_bones);
        let rest_edges: Vec<[f64; 3]> = layout
            .edge_order
            .iter()
            .map(|&e| {
                let [a, b] = edges[e as usize];
                (rest[a] - rest[b]).into()
            })
            .collect();
        Ok(Self {
            n_bones,
            n_vertices: nv,
            coupling,
            weights: w,
            rows: layout.rows,
            anchor: layout.anchor,
            vertex_position: layout.vertex_position,
            edges: edges.to_vec(),
            order_key: order_key(&layout.edge_order),
            edge_order: layout.edge_order,
            local_a: layout.edge_ends.iter().enumerate().map(|(e, ends)| 16 * (ends[0] - layout.windows[e / EDGE_CHUNK][0])).collect(),
            local_b: layout.edge_ends.iter().enumerate().map(|(e, ends)| 16 * (ends[1] - layout.windows[e / EDGE_CHUNK][0])).collect(),
            edge_ends: layout.edge_ends,
            rest_edges,
            windows: layout.windows,
            controls: controls.to_vec(),
            beta,
            control_weight,
            prior_scale,
            factor,
            scratch: Mutex::new(Scratch::default()),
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
    /// [`Self::solve_stretched`] does the same for an [`EdgeStretch`] model without
    /// materialising its `#E` edges.
    pub fn solve(
        &self,
        rotations: &[Matrix3<f64>],
        controls_pos: &[Vec3],
        prior: Option<&[Vector3<f64>]>,
        rest_edges: Option<&[Vector3<f64>]>,
    ) -> Result<Vec<Vector3<f64>>> {
        let vector = has_avx2() && has_fma();
        match rest_edges {
            Some(d) => {
                if d.len() != self.edges.len() {
                    return Err(Error::ShapeMismatch { what: "rest edge vectors", expected: self.edges.len(), got: d.len() });
                }
                self.solve_with(rotations, controls_pos, prior, None, vector, |first, out| {
                    for (o, &e) in out.iter_mut().zip(&self.edge_order[first..]) {
                        *o = d[e as usize];
                    }
                })
            }
            None => self.solve_with(rotations, controls_pos, prior, None, vector, |first, out| {
                for (o, d) in out.iter_mut().zip(&self.rest_edges[first..]) {
                    *o = Vector3::from(*d);
                }
            }),
        }
    }

    /// [`Self::solve`] with the rest-frame edges `s_e(c)` that `stretch` predicts for the
    /// full control vector `x` (3K), i.e. `solve(…, Some(&stretch.predict(x)))` up to
    /// rounding, fused: each `s_e` is blended where it is used, so no `#E` vector is
    /// allocated, written and read back. `stretch` must be laid out in this solve's edge
    /// order ([`EdgeStretch::fit`] and [`EdgeStretch::read`] with [`Self::edge_order`]).
    pub fn solve_stretched(
        &self,
        rotations: &[Matrix3<f64>],
        controls_pos: &[Vec3],
        prior: Option<&[Vector3<f64>]>,
        stretch: &EdgeStretch,
        x: &[f64],
    ) -> Result<Vec<Vector3<f64>>> {
        self.solve_stretched_with(rotations, controls_pos, prior, stretch, x, has_avx2() && has_fma())
    }

    /// [`Self::solve_stretched`], the vector passes only when `vector` (and the CPU has them).
    fn solve_stretched_with(
        &self,
        rotations: &[Matrix3<f64>],
        controls_pos: &[Vec3],
        prior: Option<&[Vector3<f64>]>,
        stretch: &EdgeStretch,
        x: &[f64],
        vector: bool,
    ) -> Result<Vec<Vector3<f64>>> {
        if stretch.n_edges() != self.edges.len() {
            return Err(Error::ShapeMismatch { what: "edge stretch model edges", expected: self.edges.len(), got: stretch.n_edges() });
        }
        if stretch.order_key() != self.order_key {
            return Err(Error::InvalidInput("the edge stretch model is laid out for another edge order than this translation solve's".into()));
        }
        if x.len() != stretch.input_dim() {
            return Err(Error::ShapeMismatch { what: "edge stretch control vector", expected: stretch.input_dim(), got: x.len() });
        }
        let beta = stretch.coefficients(x);
        self.solve_with(rotations, controls_pos, prior, Some((stretch, &beta)), vector, |first, out| stretch.edges_into(first, &beta, out))
    }

    /// The solve, with `target(first, out)` writing the rest-frame vectors that `R̃_e` rotates
    /// for the edges `first..first + out.len()` of the solve's order (a block at a time: the
    /// stretch blend vectorises over a block, not edge by edge). `stretch`: the edge-stretch
    /// model and its coefficients that `target` blends, for the fused vector pass. `vector`:
    /// take the AVX2 + FMA passes (the caller checked the CPU).
    fn solve_with(
        &self,
        rotations: &[Matrix3<f64>],
        controls_pos: &[Vec3],
        prior: Option<&[Vector3<f64>]>,
        stretch: Option<(&EdgeStretch, &[f32])>,
        vector: bool,
        target: impl Fn(usize, &mut [Vector3<f64>]) + Sync,
    ) -> Result<Vec<Vector3<f64>>> {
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
        #[cfg(not(target_arch = "x86_64"))]
        let _ = (stretch, vector);
        let nb = self.n_bones;
        let mut own = Scratch::default();
        let mut guard = self.scratch.try_lock().ok();
        let scratch = guard.as_deref_mut().unwrap_or(&mut own);
        let Scratch { frame, frame32, partial, windows } = scratch;
        let fused = vector && stretch.is_some();
        if fused {
            self.vertex_frame32(rotations, frame32);
        } else {
            self.vertex_frame(rotations, frame, vector);
        }
        let (frame, frame32) = (&frame[..], &frame32[..]);

        // The right-hand side Σ_e (w_a − w_b) r_e + β′ Σ_k w_k (c_k − a_k), with the edge
        // residual r_e = R̃_e s_e − (a_a − a_b), regrouped by vertex: Σ_v w_v g_v with
        // g_v = Σ_{e = (v, ·)} r_e − Σ_{e = (·, v)} r_e (+ β′ (c_v − a_v) at controls).
        // Per chunk of edges (the solve's order), each R̃_e s_e is added to its ends' g in
        // the chunk's window of vertices as it is made (no r_e stored), then the window's
        // w_v g_v go to the chunk's #B accumulator; the chunks' accumulators are added in
        // chunk order. The a-terms are the coupling G below.
        partial.resize_with(self.windows.len(), Vec::new);
        let pool = &*windows;
        partial.par_iter_mut().enumerate().for_each(|(chunk, acc)| {
            acc.clear();
            acc.resize(nb, Aligned4::default());
            let mut window = pool.lock().ok().and_then(|mut p| p.pop()).unwrap_or_default();
            window.clear();
            window.resize(self.windows[chunk][1] as usize, Aligned4::default());
            let (g, acc) = (rows_of_mut(&mut window), rows_of_mut(acc));
            #[cfg(target_arch = "x86_64")]
            if vector {
                // SAFETY: the caller checked AVX2 and FMA (`has_avx2`, `has_fma`).
                unsafe {
                    match stretch {
                        Some((stretch, beta)) => self.edge_sums_stretch_avx2(chunk, frame32, stretch, beta, g),
                        None => self.edge_sums_avx2(chunk, frame, &target, g),
                    }
                    self.bone_sums_avx2(chunk, g, acc);
                }
            } else {
                self.edge_sums(chunk, frame, &target, g);
                self.bone_sums(chunk, g, acc);
            }
            #[cfg(not(target_arch = "x86_64"))]
            {
                self.edge_sums(chunk, frame, &target, g);
                self.bone_sums(chunk, g, acc);
            }
            if let Ok(mut p) = pool.lock() {
                p.push(window);
            }
        });
        let mut rhs_aligned = vec![Aligned4::default(); nb];
        let rhs_rows = rows_of_mut(&mut rhs_aligned);
        for p in partial.iter() {
            for (s, a) in rhs_rows.iter_mut().zip(rows_of(p)) {
                *s = [s[0] + a[0], s[1] + a[1], s[2] + a[2], 0.0];
            }
        }
        for (&k, c) in self.controls.iter().zip(controls_pos) {
            let (bs, ws) = self.weights.row(k);
            let gk = [c[0] * self.control_weight, c[1] * self.control_weight, c[2] * self.control_weight];
            for (&j, &x) in bs.iter().zip(ws) {
                let s = &mut rhs_rows[j as usize];
                *s = [s[0] + x * gk[0], s[1] + x * gk[1], s[2] + x * gk[2], 0.0];
            }
        }
        // − Σ_k R_k G_jk, the skinned part (the vector build: R_k's columns as registers).
        let columns: Vec<[[f64; 4]; 3]> = if vector { rotations.iter().map(|r| [0, 1, 2].map(|c| [r[(0, c)], r[(1, c)], r[(2, c)], 0.0])).collect() } else { Vec::new() };
        rhs_rows.par_chunks_mut(64).enumerate().for_each(|(chunk, rows)| {
            #[cfg(target_arch = "x86_64")]
            if vector {
                // SAFETY: the caller checked AVX2 and FMA.
                return unsafe { self.coupling_avx2(chunk * 64, &columns, rows) };
            }
            let c = &self.coupling;
            for (i, s) in rows.iter_mut().enumerate() {
                let j = chunk * 64 + i;
                for p in c.offsets[j]..c.offsets[j + 1] {
                    let ra = rotations[c.bone[p] as usize] * Vector3::from(c.g[p]);
                    *s = [s[0] - ra.x, s[1] - ra.y, s[2] - ra.z, 0.0];
                }
            }
        });
        if let Some(p) = prior {
            for (s, t) in rhs_rows.iter_mut().zip(p) {
                for d in 0..3 {
                    s[d] += self.prior_scale * t[d];
                }
            }
        }
        let t = self.factor.solve(&rhs_rows, vector);
        Ok(t.iter().map(|x| Vector3::new(x[0], x[1], x[2])).collect())
    }

    /// `s_j −= Σ_k R_k G_jk` for the bones `first..first + out.len()`, `columns[k]`: `R_k`'s
    /// columns as (x, y, z, 0); three fused multiply-adds an entry (a rounding difference from
    /// the plain product).
    ///
    /// # Safety
    /// The running CPU must support AVX2 and FMA.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn coupling_avx2(&self, first: usize, columns: &[[[f64; 4]; 3]], out: &mut [[f64; 4]]) {
        use std::arch::x86_64::*;
        let c = &self.coupling;
        assert!(columns.len() == self.n_bones && first + out.len() <= self.n_bones && c.offsets.len() == self.n_bones + 1, "coupling rows");
        for (i, s) in out.iter_mut().enumerate() {
            let j = first + i;
            let (bones, g) = (&c.bone[c.offsets[j]..c.offsets[j + 1]], &c.g[c.offsets[j]..c.offsets[j + 1]]);
            // SAFETY: four f64 a row and a column; every coupled bone is below #B (by
            // construction in `rotation_coupling`).
            unsafe {
                let mut acc = _mm256_loadu_pd(s.as_ptr());
                for (&k, g) in bones.iter().zip(g) {
                    let col = columns.get_unchecked(k as usize);
                    for (d, &gd) in g.iter().enumerate() {
                        acc = _mm256_fnmadd_pd(_mm256_set1_pd(gd), _mm256_loadu_pd(col[d].as_ptr()), acc);
                    }
                }
                _mm256_storeu_pd(s.as_mut_ptr(), acc);
            }
        }
    }

    /// The edges of chunk `chunk` (the solve's order) and the first vertex of its window.
    #[inline]
    fn chunk(&self, chunk: usize, window_len: usize) -> (std::ops::Range<usize>, usize) {
        let [lo, len] = self.windows[chunk];
        assert_eq!(window_len, len as usize, "one sum per vertex of the chunk's window");
        (chunk * EDGE_CHUNK..((chunk + 1) * EDGE_CHUNK).min(self.edge_ends.len()), lo as usize)
    }

    /// `g_v += R̃_e s_e` at `a`, `−=` at `b`, for the edges of chunk `chunk`, the targets `s_e`
    /// from `target` a block at a time; `g`: the chunk's window (`g[v − first]`).
    fn edge_sums(&self, chunk: usize, frame: &[VertexFrame], target: &impl Fn(usize, &mut [Vector3<f64>]), g: &mut [[f64; 4]]) {
        let (edges, lo) = self.chunk(chunk, g.len());
        let mut targets = [Vector3::zeros(); TARGET_BLOCK];
        for first in edges.clone().step_by(TARGET_BLOCK) {
            let targets = &mut targets[..TARGET_BLOCK.min(edges.end - first)];
            target(first, targets);
            for (ends, d) in self.edge_ends[first..].iter().zip(targets.iter()) {
                let [a, b] = ends.map(|v| v as usize);
                add_edge(g, a - lo, b - lo, &rotate_by_sum(&frame[a].q, &frame[b].q, d));
            }
        }
    }

    /// [`Self::edge_sums`] for the stretched edges of `stretch` (coefficients `beta`), eight
    /// edges a register, in `f32`: each block's `s_e` straight from
    /// [`EdgeStretch::block_f32_avx2`] (never stored), the two ends' `f32` quaternions
    /// (`frame`) transposed to `w, x, y, z` registers, the rotation of [`rotate_by_sum`] lane
    /// by lane with fused multiply-adds and one division, then each `R̃_e s_e` widened to
    /// `f64` and added to its ends' sums as [`Self::rotate_add_avx2`] does. The last, partial
    /// block edge by edge in `f64` (from the `f32` quaternions).
    ///
    /// # Safety
    /// The running CPU must support AVX2 and FMA.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn edge_sums_stretch_avx2(&self, chunk: usize, frame: &[VertexFrame32], stretch: &EdgeStretch, beta: &[f32], g: &mut [[f64; 4]]) {
        use std::arch::x86_64::*;
        let (edges, lo) = self.chunk(chunk, g.len());
        assert!(edges.start % 8 == 0 && stretch.n_edges() == self.edge_ends.len() && frame.len() >= lo + g.len(), "edge chunk");
        // Both the window's quaternions and its sums are addressed from `lo` (`local_a`, `local_b`).
        let window = &frame[lo..lo + g.len()];
        let fp = window.as_ptr() as *const u8;
        let gp = g.as_mut_ptr() as *mut u8;
        let zero = _mm256_setzero_ps();
        let (neg, one, two) = (_mm256_set1_ps(-0.0), _mm256_set1_ps(1.0), _mm256_set1_ps(2.0));
        let mut e = edges.start;
        while e + 8 <= edges.end {
            // SAFETY: AVX2 and FMA (the caller's contract); edges e..e + 8 exist.
            let v = unsafe { stretch.block_f32_avx2(e / 8, beta) };
            let (oa, ob): (&[u32; 8], &[u32; 8]) = (self.local_a[e..e + 8].try_into().expect("eight edges"), self.local_b[e..e + 8].try_into().expect("eight edges"));
            // SAFETY: every local end lies in the window (by construction, `SolveOrder::new`:
            // the window spans its chunk's ends), 16 bytes (four f32, 16-byte aligned) a
            // quaternion, 32 (four f64) a sum; AVX2 and FMA (the caller's contract).
            unsafe {
                let qa = quats8_avx(fp, oa);
                let qb = quats8_avx(fp, ob);
                // The sign-aligned sum (`aligned_sum`).
                let dot = _mm256_fmadd_ps(qa[0], qb[0], _mm256_fmadd_ps(qa[1], qb[1], _mm256_fmadd_ps(qa[2], qb[2], _mm256_mul_ps(qa[3], qb[3]))));
                let sign = _mm256_and_ps(_mm256_cmp_ps::<_CMP_LT_OQ>(dot, zero), neg);
                let w = _mm256_add_ps(qa[0], _mm256_xor_ps(qb[0], sign));
                let x = _mm256_add_ps(qa[1], _mm256_xor_ps(qb[1], sign));
                let y = _mm256_add_ps(qa[2], _mm256_xor_ps(qb[2], sign));
                let z = _mm256_add_ps(qa[3], _mm256_xor_ps(qb[3], sign));
                // ((w² − |u|²) v + 2 (u·v) u + 2 w (u × v)) / |q|², as `rotate_by_sum`.
                let [vx, vy, vz] = v;
                let uu = _mm256_fmadd_ps(x, x, _mm256_fmadd_ps(y, y, _mm256_mul_ps(z, z)));
                let n2 = _mm256_fmadd_ps(w, w, uu);
                let a = _mm256_fmsub_ps(w, w, uu);
                let ud = _mm256_mul_ps(two, _mm256_fmadd_ps(x, vx, _mm256_fmadd_ps(y, vy, _mm256_mul_ps(z, vz))));
                let w2 = _mm256_add_ps(w, w);
                let cx = _mm256_fmsub_ps(y, vz, _mm256_mul_ps(z, vy));
                let cy = _mm256_fmsub_ps(z, vx, _mm256_mul_ps(x, vz));
                let cz = _mm256_fmsub_ps(x, vy, _mm256_mul_ps(y, vx));
                let inv = _mm256_div_ps(one, n2);
                // An edge no bone influences (|q|² = 0) keeps its `s_e`.
                let moved = _mm256_cmp_ps::<_CMP_GT_OQ>(n2, zero);
                let rx = _mm256_blendv_ps(vx, _mm256_mul_ps(_mm256_fmadd_ps(a, vx, _mm256_fmadd_ps(ud, x, _mm256_mul_ps(w2, cx))), inv), moved);
                let ry = _mm256_blendv_ps(vy, _mm256_mul_ps(_mm256_fmadd_ps(a, vy, _mm256_fmadd_ps(ud, y, _mm256_mul_ps(w2, cy))), inv), moved);
                let rz = _mm256_blendv_ps(vz, _mm256_mul_ps(_mm256_fmadd_ps(a, vz, _mm256_fmadd_ps(ud, z, _mm256_mul_ps(w2, cz))), inv), moved);
                // Each edge's R̃_e s_e as (x, y, z, 0) in f64, added at `a`, subtracted at `b`.
                let lo4 = transpose4([_mm256_cvtps_pd(_mm256_castps256_ps128(rx)), _mm256_cvtps_pd(_mm256_castps256_ps128(ry)), _mm256_cvtps_pd(_mm256_castps256_ps128(rz)), _mm256_setzero_pd()]);
                add_sub4(gp, &oa[..4], &ob[..4], lo4);
                let hi4 = transpose4([
                    _mm256_cvtps_pd(_mm256_extractf128_ps::<1>(rx)),
                    _mm256_cvtps_pd(_mm256_extractf128_ps::<1>(ry)),
                    _mm256_cvtps_pd(_mm256_extractf128_ps::<1>(rz)),
                    _mm256_setzero_pd(),
                ]);
                add_sub4(gp, &oa[4..], &ob[4..], hi4);
            }
            e += 8;
        }
        if e < edges.end {
            let mut targets = [Vector3::zeros(); 8];
            let targets = &mut targets[..edges.end - e];
            stretch.edges_into(e, beta, targets);
            for ((&oa, &ob), d) in self.local_a[e..].iter().zip(&self.local_b[e..]).zip(targets.iter()) {
                let (a, b) = (oa as usize / 16, ob as usize / 16);
                let (qa, qb) = (window[a].q.map(f64::from), window[b].q.map(f64::from));
                add_edge(g, a, b, &rotate_by_sum(&qa, &qb, d));
            }
        }
    }

    /// [`Self::edge_sums`] four edges a register ([`Self::rotate_add_avx2`]), the targets
    /// from `target` a block at a time.
    ///
    /// # Safety
    /// The running CPU must support AVX2 and FMA.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn edge_sums_avx2(&self, chunk: usize, frame: &[VertexFrame], target: &impl Fn(usize, &mut [Vector3<f64>]), g: &mut [[f64; 4]]) {
        const { assert!(std::mem::size_of::<Vector3<f64>>() == 24) };
        let (edges, lo) = self.chunk(chunk, g.len());
        assert!(frame.len() >= self.n_vertices, "edge chunk");
        let mut targets = [Vector3::zeros(); TARGET_BLOCK];
        for first in edges.clone().step_by(TARGET_BLOCK) {
            let n = TARGET_BLOCK.min(edges.end - first);
            target(first, &mut targets[..n]);
            let tp = targets.as_ptr() as *const f64;
            let mut i = 0;
            while i + 4 <= n {
                // SAFETY: targets i..i + 4 exist (three f64 each); AVX2 and FMA (the caller's
                // contract); the ends as in `edge_sums_stretch_avx2`.
                unsafe {
                    let [a, b, c, d] = [0, 1, 2, 3].map(|j| crate::load_xyz0(tp.add(3 * (i + j))));
                    let [x, y, z, _] = transpose4([a, b, c, d]);
                    self.rotate_add_avx2(first + i, [x, y, z], frame, lo, g);
                }
                i += 4;
            }
            for (ends, d) in self.edge_ends[first + i..first + n].iter().zip(&targets[i..n]) {
                let [a, b] = ends.map(|v| v as usize);
                add_edge(g, a - lo, b - lo, &rotate_by_sum(&frame[a].q, &frame[b].q, d));
            }
        }
    }

    /// The four edges `e4..e4 + 4` (the solve's order) rotated and added to their ends' sums:
    /// `v` their targets `s_e` (x, y, z registers, lane = edge), the two ends' quaternions
    /// transposed to `w, x, y, z` registers, the rotation of [`rotate_by_sum`] lane by lane
    /// with fused multiply-adds and one division (a rounding difference from the plain
    /// pass), then each edge's `R̃_e s_e` as one (x, y, z, 0) register added at `a` and
    /// subtracted at `b` in `g` (the window from vertex `lo`).
    ///
    /// # Safety
    /// The running CPU must support AVX2 and FMA; the four edges' ends must lie in `frame`
    /// and in `lo..lo + g.len()`. Always inlined into its (AVX2 + FMA) caller.
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn rotate_add_avx2(&self, e4: usize, v: [std::arch::x86_64::__m256d; 3], frame: &[VertexFrame], lo: usize, g: &mut [[f64; 4]]) {
        use std::arch::x86_64::*;
        let ends: &[[u32; 2]; 4] = self.edge_ends[e4..e4 + 4].try_into().expect("four edges");
        debug_assert!(ends.iter().flatten().all(|&p| (p as usize) < frame.len() && (p as usize).wrapping_sub(lo) < g.len()));
        let fp = frame.as_ptr() as *const f64;
        // SAFETY: the ends are vertices of `frame` (the caller's contract).
        let qa = unsafe { transpose4(ends.map(|[a, _]| _mm256_load_pd(fp.add(4 * a as usize)))) };
        let qb = unsafe { transpose4(ends.map(|[_, b]| _mm256_load_pd(fp.add(4 * b as usize)))) };
        let zero = _mm256_setzero_pd();
        let (neg, one, two) = (_mm256_set1_pd(-0.0), _mm256_set1_pd(1.0), _mm256_set1_pd(2.0));
        // The sign-aligned sum (`aligned_sum`).
        let dot = _mm256_fmadd_pd(qa[0], qb[0], _mm256_fmadd_pd(qa[1], qb[1], _mm256_fmadd_pd(qa[2], qb[2], _mm256_mul_pd(qa[3], qb[3]))));
        let sign = _mm256_and_pd(_mm256_cmp_pd::<_CMP_LT_OQ>(dot, zero), neg);
        let [w, x, y, z] = [0, 1, 2, 3].map(|c| _mm256_add_pd(qa[c], _mm256_xor_pd(qb[c], sign)));
        // ((w² − |u|²) v + 2 (u·v) u + 2 w (u × v)) / |q|², as `rotate_by_sum`.
        let uu = _mm256_fmadd_pd(x, x, _mm256_fmadd_pd(y, y, _mm256_mul_pd(z, z)));
        let n2 = _mm256_fmadd_pd(w, w, uu);
        let a = _mm256_fmsub_pd(w, w, uu);
        let ud = _mm256_mul_pd(two, _mm256_fmadd_pd(x, v[0], _mm256_fmadd_pd(y, v[1], _mm256_mul_pd(z, v[2]))));
        let w2 = _mm256_add_pd(w, w);
        let c = [
            _mm256_fmsub_pd(y, v[2], _mm256_mul_pd(z, v[1])),
            _mm256_fmsub_pd(z, v[0], _mm256_mul_pd(x, v[2])),
            _mm256_fmsub_pd(x, v[1], _mm256_mul_pd(y, v[0])),
        ];
        let u = [x, y, z];
        let inv = _mm256_div_pd(one, n2);
        // An edge no bone influences (|q|² = 0) keeps its `s_e`.
        let moved = _mm256_cmp_pd::<_CMP_GT_OQ>(n2, zero);
        let r = [0, 1, 2].map(|k| {
            let rk = _mm256_fmadd_pd(a, v[k], _mm256_fmadd_pd(ud, u[k], _mm256_mul_pd(w2, c[k])));
            _mm256_blendv_pd(v[k], _mm256_mul_pd(rk, inv), moved)
        });
        let per_edge = transpose4([r[0], r[1], r[2], zero]);
        let gp = g.as_mut_ptr() as *mut f64;
        for (&[a, b], t) in ends.iter().zip(per_edge) {
            // SAFETY: both ends lie in the window (the caller's contract), four f64 a vertex.
            unsafe {
                let pa = gp.add(4 * (a as usize - lo));
                _mm256_storeu_pd(pa, _mm256_add_pd(_mm256_loadu_pd(pa), t));
                let pb = gp.add(4 * (b as usize - lo));
                _mm256_storeu_pd(pb, _mm256_sub_pd(_mm256_loadu_pd(pb), t));
            }
        }
    }

    /// `acc_j += Σ_v w_vj g_v` over the window of chunk `chunk` (`g[v − first]`, in order;
    /// `acc`: #B, xyz and a 0), the padded rows (padding adds `0 · g_v`).
    fn bone_sums(&self, chunk: usize, g: &[[f64; 4]], acc: &mut [[f64; 4]]) {
        let (_, lo) = self.chunk(chunk, g.len());
        let rows = &self.rows;
        for (i, gv) in g.iter().enumerate() {
            for s in 0..rows.width {
                let k = rows.at(lo + i, s);
                let (sum, x) = (&mut acc[rows.bone[k] as usize], rows.weight[k]);
                *sum = [sum[0] + x * gv[0], sum[1] + x * gv[1], sum[2] + x * gv[2], 0.0];
            }
        }
    }

    /// [`Self::bone_sums`] with `g_v` and each bone's accumulator in one register (xyz, 0),
    /// updated by a fused multiply-add (a rounding difference from the plain sums).
    ///
    /// # Safety
    /// The running CPU must support AVX2 and FMA.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn bone_sums_avx2(&self, chunk: usize, g: &[[f64; 4]], acc: &mut [[f64; 4]]) {
        let (_, lo) = self.chunk(chunk, g.len());
        assert_eq!(acc.len(), self.n_bones, "one accumulator per bone");
        let rows = &self.rows;
        assert!((lo + g.len()).div_ceil(4) * 4 * rows.width <= rows.bone.len(), "window rows");
        // SAFETY (all three): AVX2 and FMA (the caller's contract), the rows exist (asserted).
        match rows.width {
            4 => unsafe { self.bone_sums_width_avx2(lo, 4, g, acc) },
            8 => unsafe { self.bone_sums_width_avx2(lo, 8, g, acc) },
            w => unsafe { self.bone_sums_width_avx2(lo, w, g, acc) },
        }
    }

    /// [`Self::bone_sums_avx2`] for rows of `width` slots (a constant where inlined).
    ///
    /// # Safety
    /// The running CPU must support AVX2 and FMA; the rows of the window must exist.
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn bone_sums_width_avx2(&self, lo: usize, width: usize, g: &[[f64; 4]], acc: &mut [[f64; 4]]) {
        use std::arch::x86_64::*;
        let rows = &self.rows;
        let a_ptr = acc.as_mut_ptr() as *mut f64;
        let (bp, wp) = (rows.bone.as_ptr(), rows.weight.as_ptr());
        for (i, gv) in g.iter().enumerate() {
            let p = lo + i;
            let k0 = (p / 4) * 4 * width + p % 4;
            // SAFETY: four f64 a vertex; the rows exist (the caller's contract); every bone
            // index is below #B (checked in `new`), four f64 a bone; AVX2 and FMA.
            unsafe {
                let gv = _mm256_loadu_pd(gv.as_ptr());
                for s in 0..width {
                    let k = k0 + 4 * s;
                    let p = a_ptr.add(4 * *bp.add(k) as usize);
                    _mm256_storeu_pd(p, _mm256_fmadd_pd(_mm256_set1_pd(*wp.add(k)), gv, _mm256_loadu_pd(p)));
                }
            }
        }
    }

    /// Per vertex (the solve's order, padded to a multiple of 4) its blended quaternion.
    fn vertex_frame(&self, rotations: &[Matrix3<f64>], frame: &mut Vec<VertexFrame>, vector: bool) {
        let aligned = unit_quaternions(rotations);
        let quats = rows_of(&aligned);
        assert_eq!(quats.len(), self.n_bones, "one rotation per bone");
        frame.resize(self.anchor.len(), VertexFrame::default());
        #[cfg(not(target_arch = "x86_64"))]
        let _ = vector;
        frame.par_chunks_mut(FRAME_CHUNK).enumerate().for_each(|(chunk, out)| {
            #[cfg(target_arch = "x86_64")]
            if vector {
                // SAFETY: the caller checked AVX2 and FMA.
                return unsafe { self.frame_chunk_avx2(chunk * FRAME_CHUNK, quats, out) };
            }
            self.frame_chunk(chunk * FRAME_CHUNK, quats, out)
        });
    }

    /// [`Self::vertex_frame`] in `f32` (the vector build; rounded from its `f64` blends).
    fn vertex_frame32(&self, rotations: &[Matrix3<f64>], frame: &mut Vec<VertexFrame32>) {
        let aligned = unit_quaternions(rotations);
        let quats = rows_of(&aligned);
        assert_eq!(quats.len(), self.n_bones, "one rotation per bone");
        frame.resize(self.anchor.len(), VertexFrame32::default());
        frame.par_chunks_mut(FRAME_CHUNK).enumerate().for_each(|(chunk, out)| {
            #[cfg(target_arch = "x86_64")]
            if has_avx2() && has_fma() {
                // SAFETY: AVX2 and FMA checked just above.
                return unsafe { self.frame_chunk32_avx2(chunk * FRAME_CHUNK, quats, out) };
            }
            let mut wide = vec![VertexFrame::default(); out.len()];
            self.frame_chunk(chunk * FRAME_CHUNK, quats, &mut wide);
            for (o, f) in out.iter_mut().zip(&wide) {
                o.q = f.q.map(|x| x as f32);
            }
        });
    }

    /// [`Self::frame_chunk`] four vertices a register: per slot the four vertices' bone
    /// quaternions transposed to `w, x, y, z` registers, the sign test against the anchors'
    /// and the weighted sum with fused multiply-adds (a rounding difference from the plain
    /// blend; a dot product within rounding of 0 may take the other sign, as between any
    /// two orders of its sum).
    ///
    /// # Safety
    /// The running CPU must support AVX2 and FMA.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn frame_chunk_avx2(&self, first: usize, quats: &[[f64; 4]], out: &mut [VertexFrame]) {
        assert!(first % 4 == 0 && out.len() % 4 == 0 && first + out.len() <= self.anchor.len() && quats.len() == self.n_bones, "frame chunk");
        for (group, o) in out.chunks_exact_mut(4).enumerate() {
            // SAFETY: AVX2 and FMA (the caller's contract); the group exists (asserted).
            let q = unsafe { self.frame_group_avx2(first + 4 * group, self.rows.width, quats) };
            for (f, qv) in o.iter_mut().zip(q) {
                // SAFETY: a frame is four f64, 32-byte aligned.
                unsafe { std::arch::x86_64::_mm256_store_pd(f.q.as_mut_ptr(), qv) };
            }
        }
    }

    /// [`Self::frame_chunk_avx2`] rounded to `f32`.
    ///
    /// # Safety
    /// The running CPU must support AVX2 and FMA.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn frame_chunk32_avx2(&self, first: usize, quats: &[[f64; 4]], out: &mut [VertexFrame32]) {
        use std::arch::x86_64::*;
        assert!(first % 4 == 0 && out.len() % 4 == 0 && first + out.len() <= self.anchor.len() && quats.len() == self.n_bones, "frame chunk");
        let store = |o: &mut [VertexFrame32], q: [__m256d; 4]| {
            for (f, qv) in o.iter_mut().zip(q) {
                // SAFETY: a frame is four f32, 16-byte aligned; AVX (the caller's contract).
                unsafe { _mm_store_ps(f.q.as_mut_ptr(), _mm256_cvtpd_ps(qv)) };
            }
        };
        // SAFETY (the groups): AVX2 and FMA (the caller's contract); the groups exist (asserted).
        match self.rows.width {
            4 => out.chunks_exact_mut(4).enumerate().for_each(|(i, o)| store(o, unsafe { self.frame_group_avx2(first + 4 * i, 4, quats) })),
            w => out.chunks_exact_mut(4).enumerate().for_each(|(i, o)| store(o, unsafe { self.frame_group_avx2(first + 4 * i, w, quats) })),
        }
    }

    /// The blended quaternions of the four vertices `p..p + 4` (`p` a multiple of 4, below
    /// the padded vertex count), one register each; `width`: the rows' (a constant where
    /// inlined).
    ///
    /// # Safety
    /// The running CPU must support AVX2 and FMA; always inlined into its (AVX2 + FMA) caller.
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn frame_group_avx2(&self, p: usize, width: usize, quats: &[[f64; 4]]) -> [std::arch::x86_64::__m256d; 4] {
        use std::arch::x86_64::*;
        let rows = &self.rows;
        debug_assert!(width == rows.width && p % 4 == 0 && (p + 4) * width <= rows.bone.len() && p + 4 <= self.anchor.len());
        let base = p * width;
        let qp = quats.as_ptr() as *const f64;
        let load = |bones: *const u32| -> [__m256d; 4] {
            // SAFETY: four indices (the caller's contract); every bone index (rows and
            // anchors) is below #B = quats.len() (checked in `new` and by the callers), four
            // f64 a quaternion; AVX2 (the caller's contract).
            unsafe { transpose4([0, 1, 2, 3].map(|i| _mm256_loadu_pd(qp.add(4 * *bones.add(i) as usize)))) }
        };
        // SAFETY (the intrinsics and the row reads): AVX2 and FMA, and the group's rows, the
        // caller's contract.
        unsafe {
            let (zero, neg) = (_mm256_setzero_pd(), _mm256_set1_pd(-0.0));
            let r = load(self.anchor.as_ptr().add(p));
            let mut q = [zero; 4];
            for s in 0..width {
                let qj = load(rows.bone.as_ptr().add(base + 4 * s));
                let dot = _mm256_fmadd_pd(qj[0], r[0], _mm256_fmadd_pd(qj[1], r[1], _mm256_fmadd_pd(qj[2], r[2], _mm256_mul_pd(qj[3], r[3]))));
                let sign = _mm256_and_pd(_mm256_cmp_pd::<_CMP_LT_OQ>(dot, zero), neg);
                let x = _mm256_xor_pd(_mm256_loadu_pd(rows.weight.as_ptr().add(base + 4 * s)), sign);
                for c in 0..4 {
                    q[c] = _mm256_fmadd_pd(x, qj[c], q[c]);
                }
            }
            transpose4(q)
        }
    }

    /// The blended quaternions of the vertices `first..first + out.len()` (the solve's order).
    fn frame_chunk(&self, first: usize, quats: &[[f64; 4]], out: &mut [VertexFrame]) {
        let rows = &self.rows;
        for (i, f) in out.iter_mut().enumerate() {
            let p = first + i;
            let reference = quats[self.anchor[p] as usize];
            let mut q = [0.0; 4];
            for s in 0..rows.width {
                let k = rows.at(p, s);
                let (qj, x) = (&quats[rows.bone[k] as usize], rows.weight[k]);
                let dot = qj[0] * reference[0] + qj[1] * reference[1] + qj[2] * reference[2] + qj[3] * reference[3];
                let xs = if dot < 0.0 { -x } else { x };
                for c in 0..4 {
                    q[c] += xs * qj[c];
                }
            }
            *f = VertexFrame { q };
        }
    }

    /// The rest edges `(a, b)`, #E, in the order `solve`'s `rest_edges` uses.
    pub fn edges(&self) -> &[[usize; 2]] {
        &self.edges
    }

    /// The edge at each position of the solve's order (#E, indices into [`Self::edges`]): the
    /// layout an [`EdgeStretch`] used with this solve keeps its edges in.
    pub fn edge_order(&self) -> &[u32] {
        &self.edge_order
    }

    /// `R̃_e` of every edge (#E, the order of [`Self::edges`]) for bone rotations `rotations`
    /// (#B), as [`Self::solve`] uses it.
    pub fn edge_rotations(&self, rotations: &[Matrix3<f64>]) -> Vec<UnitQuaternion<f64>> {
        let mut frame = Vec::new();
        self.vertex_frame(rotations, &mut frame, has_avx2() && has_fma());
        let at = |v: usize| &frame[self.vertex_position[v] as usize].q;
        self.edges
            .par_iter()
            .with_min_len(4096)
            .map(|&[a, b]| {
                let sum = aligned_sum(at(a), at(b));
                let norm = sum.iter().map(|x| x * x).sum::<f64>().sqrt();
                if norm > 0.0 {
                    UnitQuaternion::new_unchecked(Quaternion::new(sum[0] / norm, sum[1] / norm, sum[2] / norm, sum[3] / norm))
                } else {
                    UnitQuaternion::identity()
                }
            })
            .collect()
    }
}

/// `L` of `P N Pᵀ = L Lᵀ` for the per-frame solve with three right-hand sides, each row's
/// x, y, z (and a 0) in one register: a forward pass by columns (each column's updates go to
/// distinct rows), a backward pass by rows of `Lᵀ` (dot products, two accumulators). faer's
/// own solve takes a column of the right-hand side at a time through generic code.
#[derive(Debug, Clone, Default)]
struct TriangularFactor {
    /// `perm[i]`: the row of `N` at row `i` of `P N Pᵀ`, #B.
    perm: Vec<u32>,
    /// `1 / L_jj`, #B.
    inv_diag: Vec<f64>,
    /// Column `j`'s entries below the diagonal: `row[offsets[j]..offsets[j + 1]]`, `value[..]`.
    offsets: Vec<u32>,
    row: Vec<u32>,
    value: Vec<f64>,
}

impl TriangularFactor {
    /// From faer's simplicial factor (the diagonal first in each column).
    #[track_caller]
    fn new(symbolic: &SymbolicCholesky<usize>, values: &[f64]) -> Self {
        let SymbolicCholeskyRaw::Simplicial(simplicial) = symbolic.raw() else { panic!("the translation solve factorises N simplicially") };
        let l = simplicial.factor();
        let (col_ptr, row_idx) = (l.col_ptr(), l.row_idx());
        let n = symbolic.nrows();
        let perm: Vec<u32> = match symbolic.perm() {
            Some(p) => p.arrays().0.iter().map(|&i| i as u32).collect(),
            None => (0..n as u32).collect(),
        };
        let mut out = TriangularFactor { perm, offsets: vec![0], ..Default::default() };
        for j in 0..n {
            let (s, e) = (col_ptr[j], col_ptr[j + 1]);
            assert!(e > s && row_idx[s] == j, "Cholesky factor: the diagonal first in each column");
            out.inv_diag.push(1.0 / values[s]);
            for p in s + 1..e {
                assert!(row_idx[p] > j && row_idx[p] < n, "Cholesky factor: lower triangular");
                out.row.push(row_idx[p] as u32);
                out.value.push(values[p]);
            }
            out.offsets.push(out.row.len() as u32);
        }
        out
    }

    /// `N⁻¹ b` for the right-hand sides `b` (#B rows of x, y, z, 0); `vector`: the AVX2 + FMA
    /// build (the caller checked the CPU; fused multiply-adds, a rounding difference).
    fn solve(&self, b: &[[f64; 4]], vector: bool) -> Vec<[f64; 4]> {
        let n = self.perm.len();
        assert_eq!(b.len(), n, "one right-hand side row per bone");
        let mut aligned: Vec<Aligned4> = self.perm.iter().map(|&i| Aligned4(b[i as usize])).collect();
        let x = rows_of_mut(&mut aligned);
        #[cfg(target_arch = "x86_64")]
        if vector {
            // SAFETY: the caller checked AVX2 and FMA.
            unsafe { self.solve_in_place_avx2(x) };
            return self.unpermuted(x);
        }
        #[cfg(not(target_arch = "x86_64"))]
        let _ = vector;
        for j in 0..n {
            let xj = x[j].map(|c| c * self.inv_diag[j]);
            x[j] = xj;
            for p in self.offsets[j] as usize..self.offsets[j + 1] as usize {
                let (xi, l) = (&mut x[self.row[p] as usize], self.value[p]);
                *xi = [xi[0] - l * xj[0], xi[1] - l * xj[1], xi[2] - l * xj[2], 0.0];
            }
        }
        for i in (0..n).rev() {
            let mut s = x[i];
            for p in self.offsets[i] as usize..self.offsets[i + 1] as usize {
                let (xj, l) = (&x[self.row[p] as usize], self.value[p]);
                s = [s[0] - l * xj[0], s[1] - l * xj[1], s[2] - l * xj[2], 0.0];
            }
            x[i] = s.map(|c| c * self.inv_diag[i]);
        }
        self.unpermuted(x)
    }

    /// Back from the factor's order.
    fn unpermuted(&self, x: &[[f64; 4]]) -> Vec<[f64; 4]> {
        let mut out = vec![[0.0; 4]; x.len()];
        for (xi, &i) in x.iter().zip(&self.perm) {
            out[i as usize] = *xi;
        }
        out
    }

    /// Both passes of [`Self::solve`] on `x` (the factor's order), a row a register.
    ///
    /// # Safety
    /// The running CPU must support AVX2 and FMA.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn solve_in_place_avx2(&self, x: &mut [[f64; 4]]) {
        use std::arch::x86_64::*;
        let n = self.perm.len();
        assert!(x.len() == n && self.inv_diag.len() == n && self.offsets.len() == n + 1 && self.offsets[n] as usize == self.row.len(), "factor");
        let xp = x.as_mut_ptr() as *mut f64;
        // SAFETY (all accesses): rows below n (asserted in `new`), four f64 a row; the
        // offsets within `row` and `value` (asserted above, increasing by construction).
        unsafe {
            for j in 0..n {
                let xj = _mm256_mul_pd(_mm256_loadu_pd(xp.add(4 * j)), _mm256_set1_pd(*self.inv_diag.get_unchecked(j)));
                _mm256_storeu_pd(xp.add(4 * j), xj);
                for p in *self.offsets.get_unchecked(j) as usize..*self.offsets.get_unchecked(j + 1) as usize {
                    let xi = xp.add(4 * *self.row.get_unchecked(p) as usize);
                    _mm256_storeu_pd(xi, _mm256_fnmadd_pd(_mm256_set1_pd(*self.value.get_unchecked(p)), xj, _mm256_loadu_pd(xi)));
                }
            }
            for i in (0..n).rev() {
                let (s, e) = (*self.offsets.get_unchecked(i) as usize, *self.offsets.get_unchecked(i + 1) as usize);
                let (mut a0, mut a1) = (_mm256_loadu_pd(xp.add(4 * i)), _mm256_setzero_pd());
                let mut p = s;
                while p + 2 <= e {
                    a0 = _mm256_fnmadd_pd(_mm256_set1_pd(*self.value.get_unchecked(p)), _mm256_loadu_pd(xp.add(4 * *self.row.get_unchecked(p) as usize)), a0);
                    a1 = _mm256_fnmadd_pd(_mm256_set1_pd(*self.value.get_unchecked(p + 1)), _mm256_loadu_pd(xp.add(4 * *self.row.get_unchecked(p + 1) as usize)), a1);
                    p += 2;
                }
                if p < e {
                    a0 = _mm256_fnmadd_pd(_mm256_set1_pd(*self.value.get_unchecked(p)), _mm256_loadu_pd(xp.add(4 * *self.row.get_unchecked(p) as usize)), a0);
                }
                _mm256_storeu_pd(xp.add(4 * i), _mm256_mul_pd(_mm256_add_pd(a0, a1), _mm256_set1_pd(*self.inv_diag.get_unchecked(i))));
            }
        }
    }
}

/// The solve's order and the per-frame data laid out in it (see [`PoissonTranslation`]).
struct SolveOrder {
    vertex_position: Vec<u32>,
    edge_order: Vec<u32>,
    edge_ends: Vec<[u32; 2]>,
    windows: Vec<[u32; 2]>,
    rows: PaddedRows,
    anchor: Vec<u32>,
}

impl SolveOrder {
    /// For `nv` vertices, the `edges` (caller's order), the weights `w` (caller's order),
    /// each vertex's anchor bone (`u32::MAX`: none) and `#B`.
    fn new(nv: usize, edges: &[[usize; 2]], w: &SparseRows, anchor_of: &[u32], n_bones: usize) -> Self {
        let order = crate::cuthill_mckee::cuthill_mckee(nv, edges);
        let mut vertex_position = vec![0u32; nv];
        for (p, &v) in order.iter().enumerate() {
            vertex_position[v as usize] = p as u32;
        }
        let ends = |e: u32| edges[e as usize].map(|v| vertex_position[v]);
        let mut edge_order: Vec<u32> = (0..edges.len() as u32).collect();
        edge_order.sort_unstable_by_key(|&e| {
            let [a, b] = ends(e);
            (a.min(b), a.max(b), e)
        });
        let edge_ends: Vec<[u32; 2]> = edge_order.iter().map(|&e| ends(e)).collect();
        let windows = edge_ends
            .chunks(EDGE_CHUNK)
            .map(|c| {
                let (lo, hi) = c.iter().flatten().fold((u32::MAX, 0), |(lo, hi), &p| (lo.min(p), hi.max(p)));
                [lo, hi - lo + 1]
            })
            .collect();
        let longest = (0..nv).map(|v| w.row(v).0.len()).max().unwrap_or(0);
        let width = longest.div_ceil(4).max(1) * 4;
        let padded = nv.div_ceil(4) * 4;
        let mut rows = PaddedRows { width, bone: vec![0; padded * width], weight: vec![0.0; padded * width] };
        let mut anchor = vec![0u32; padded];
        for (p, &v) in order.iter().enumerate() {
            let (bs, ws) = w.row(v as usize);
            for s in 0..width {
                let k = rows.at(p, s);
                rows.bone[k] = bs.get(s).or(bs.first()).copied().unwrap_or(0);
                rows.weight[k] = ws.get(s).copied().unwrap_or(0.0);
            }
            anchor[p] = if anchor_of[v as usize] == u32::MAX { 0 } else { anchor_of[v as usize] };
        }
        assert!(rows.bone.iter().chain(&anchor).all(|&j| (j as usize) < n_bones), "padded rows: bone out of range");
        Self { vertex_position, edge_order, edge_ends, windows, rows, anchor }
    }
}

/// `g[a] += r`, `g[b] −= r` (xyz of an `(x, y, z, 0)` sum).
#[inline(always)]
fn add_edge(g: &mut [[f64; 4]], a: usize, b: usize, r: &Vector3<f64>) {
    let (sa, sb) = (&mut g[a], r);
    *sa = [sa[0] + sb.x, sa[1] + sb.y, sa[2] + sb.z, 0.0];
    let s = &mut g[b];
    *s = [s[0] - r.x, s[1] - r.y, s[2] - r.z, 0.0];
}

/// The `f32` quaternions at the byte offsets `off` from `fp` (16-byte aligned), transposed
/// to `w, x, y, z` registers, lane = vertex.
///
/// # Safety
/// The running CPU must support AVX; every offset must address a quaternion. Always inlined
/// into its (AVX2 + FMA) caller.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn quats8_avx(fp: *const u8, off: &[u32; 8]) -> [std::arch::x86_64::__m256; 4] {
    use std::arch::x86_64::*;
    // SAFETY: the caller's contract.
    unsafe {
        let ld = |i: usize| _mm_load_ps(fp.add(off[i] as usize) as *const f32);
        let m0 = _mm256_insertf128_ps::<1>(_mm256_castps128_ps256(ld(0)), ld(4));
        let m1 = _mm256_insertf128_ps::<1>(_mm256_castps128_ps256(ld(1)), ld(5));
        let m2 = _mm256_insertf128_ps::<1>(_mm256_castps128_ps256(ld(2)), ld(6));
        let m3 = _mm256_insertf128_ps::<1>(_mm256_castps128_ps256(ld(3)), ld(7));
        let (t0, t1) = (_mm256_unpacklo_ps(m0, m1), _mm256_unpackhi_ps(m0, m1));
        let (t2, t3) = (_mm256_unpacklo_ps(m2, m3), _mm256_unpackhi_ps(m2, m3));
        [_mm256_shuffle_ps::<0x44>(t0, t2), _mm256_shuffle_ps::<0xee>(t0, t2), _mm256_shuffle_ps::<0x44>(t1, t3), _mm256_shuffle_ps::<0xee>(t1, t3)]
    }
}

/// `t[i]` added to the (x, y, z, 0) sum at byte offset `2·a[i]` from `gp`, subtracted at
/// `2·b[i]` (the `f32` quaternion offsets of `local_a`, `local_b`), four edges.
///
/// # Safety
/// The running CPU must support AVX; every offset must address a sum. Always inlined into
/// its (AVX2 + FMA) caller.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn add_sub4(gp: *mut u8, a: &[u32], b: &[u32], t: [std::arch::x86_64::__m256d; 4]) {
    use std::arch::x86_64::*;
    for i in 0..4 {
        // SAFETY: the caller's contract.
        unsafe {
            let pa = gp.add(2 * *a.get_unchecked(i) as usize) as *mut f64;
            _mm256_storeu_pd(pa, _mm256_add_pd(_mm256_loadu_pd(pa), t[i]));
            let pb = gp.add(2 * *b.get_unchecked(i) as usize) as *mut f64;
            _mm256_storeu_pd(pb, _mm256_sub_pd(_mm256_loadu_pd(pb), t[i]));
        }
    }
}

/// The 4 × 4 transpose of four registers (rows ↔ lanes).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
fn transpose4(m: [std::arch::x86_64::__m256d; 4]) -> [std::arch::x86_64::__m256d; 4] {
    use std::arch::x86_64::*;
    let [a, b, c, d] = m;
    let (t0, t1) = (_mm256_unpacklo_pd(a, b), _mm256_unpackhi_pd(a, b));
    let (t2, t3) = (_mm256_unpacklo_pd(c, d), _mm256_unpackhi_pd(c, d));
    [
        _mm256_permute2f128_pd::<0x20>(t0, t2),
        _mm256_permute2f128_pd::<0x20>(t1, t3),
        _mm256_permute2f128_pd::<0x31>(t0, t2),
        _mm256_permute2f128_pd::<0x31>(t1, t3),
    ]
}

/// [`RotationCoupling`] for weights `w` (#V rows), their transpose `bone_vertices` (#B rows),
/// the rest positions, edges and signed incidence, controls and `β′`. Per bone `j`, in
/// parallel, a dense accumulator over the bones `k` it meets through an edge or a control.
#[allow(clippy::too_many_arguments)]
fn rotation_coupling(
    w: &SparseRows,
    bone_vertices: &SparseRows,
    rest: &[Vector3<f64>],
    edges: &[[usize; 2]],
    incidence_offsets: &[usize],
    incidence: &[u32],
    controls: &[usize],
    control_weight: f64,
    n_bones: usize,
) -> RotationCoupling {
    // Per bone the controls it weighs: (vertex, w_kj), repeats kept (they count twice).
    let mut control_rows: Vec<Vec<(usize, f64)>> = vec![Vec::new(); n_bones];
    for &k in controls {
        let (bs, ws) = w.row(k);
        for (&j, &x) in bs.iter().zip(ws) {
            control_rows[j as usize].push((k, x));
        }
    }
    let rows: Vec<Vec<(u32, [f64; 3])>> = (0..n_bones)
        .into_par_iter()
        .with_min_len(16)
        .map_init(
            || (vec![[0.0f64; 3]; n_bones], vec![false; n_bones], Vec::<u32>::new()),
            |(acc, seen, touched), j| {
                let mut add = |k: u32, s: f64, p: &Vector3<f64>| {
                    let ku = k as usize;
                    if !seen[ku] {
                        seen[ku] = true;
                        touched.push(k);
                    }
                    let a = &mut acc[ku];
                    a[0] += s * p.x;
                    a[1] += s * p.y;
                    a[2] += s * p.z;
                };
                let (vs, xs) = bone_vertices.row(j);
                for (&v, &wvj) in vs.iter().zip(xs) {
                    let v = v as usize;
                    for &e in &incidence[incidence_offsets[v]..incidence_offsets[v + 1]] {
                        let sign = if e & INCOMING == 0 { wvj } else { -wvj };
                        let [a, b] = edges[(e & !INCOMING) as usize];
                        let (ba, wa) = w.row(a);
                        for (&k, &x) in ba.iter().zip(wa) {
                            add(k, sign * x, &rest[a]);
                        }
                        let (bb, wb) = w.row(b);
                        for (&k, &x) in bb.iter().zip(wb) {
                            add(k, -sign * x, &rest[b]);
                        }
                    }
                }
                for &(c, wcj) in &control_rows[j] {
                    let (bs, ws) = w.row(c);
                    for (&k, &x) in bs.iter().zip(ws) {
                        add(k, control_weight * wcj * x, &rest[c]);
                    }
                }
                touched.sort_unstable();
                let row: Vec<(u32, [f64; 3])> = touched
                    .iter()
                    .map(|&k| {
                        let ku = k as usize;
                        seen[ku] = false;
                        (k, std::mem::replace(&mut acc[ku], [0.0; 3]))
                    })
                    .collect();
                touched.clear();
                row
            },
        )
        .collect();
    let mut out = RotationCoupling { offsets: Vec::with_capacity(n_bones + 1), ..Default::default() };
    out.offsets.push(0);
    for row in rows {
        for (k, g) in row {
            out.bone.push(k);
            out.g.push(g);
        }
        out.offsets.push(out.bone.len());
    }
    out
}

/// Whether the per-frame passes may take their AVX2 builds.
fn has_avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    return std::arch::is_x86_feature_detected!("avx2");
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// Whether the running CPU has FMA (with AVX2: the fused vector passes).
fn has_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    return std::arch::is_x86_feature_detected!("fma");
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// `[w, i, j, k]` of each rotation's unit quaternion.
fn unit_quaternions(rotations: &[Matrix3<f64>]) -> Vec<Aligned4> {
    rotations
        .iter()
        .map(|r| {
            let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(*r));
            Aligned4([q.w, q.i, q.j, q.k])
        })
        .collect()
}

/// The sign-aligned sum of an edge's two vertex blends: the quaternion blend with the
/// midpoint weights `½(w_a + w_b)`, computed per vertex once instead of per edge.
#[inline]
fn aligned_sum(qa: &[f64; 4], qb: &[f64; 4]) -> [f64; 4] {
    let dot = qa[0] * qb[0] + qa[1] * qb[1] + qa[2] * qb[2] + qa[3] * qb[3];
    let s = if dot < 0.0 { -1.0 } else { 1.0 };
    [qa[0] + s * qb[0], qa[1] + s * qb[1], qa[2] + s * qb[2], qa[3] + s * qb[3]]
}

/// `R̃_e v`, `R̃_e` the normalised [`aligned_sum`] of `qa` and `qb`; `v` itself for an edge
/// that no bone influences. For `q = (w, u)` of any length the rotation by `q/|q|` is
/// `((w² − |u|²) v + 2 (u·v) u + 2 w (u × v)) / |q|²`: no square root, one division.
#[inline]
fn rotate_by_sum(qa: &[f64; 4], qb: &[f64; 4], v: &Vector3<f64>) -> Vector3<f64> {
    let [w, x, y, z] = aligned_sum(qa, qb);
    let uu = x * x + y * y + z * z;
    let n2 = w * w + uu;
    if !(n2 > 0.0) {
        return *v;
    }
    let u = Vector3::new(x, y, z);
    ((w * w - uu) * v + (2.0 * u.dot(v)) * u + (2.0 * w) * u.cross(v)) / n2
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

    /// Random large bone rotations (any axis, up to ±3 rad).
    fn random_rotations(n: usize, seed: &mut u64) -> Vec<Matrix3<f64>> {
        (0..n).map(|_| Rotation3::from_euler_angles(3.0 * lcg(seed), 1.5 * lcg(seed), 3.0 * lcg(seed)).into_inner()).collect()
    }

    #[test]
    fn the_solve_order_is_a_permutation_with_narrow_windows() {
        let rig = grid_rig(70, 5, 4); // 14,491 edges: two chunks, the second partial
        let solver = PoissonTranslation::new(&rig.rest, &rig.edges, &rig.weights, rig.n_bones, &controls(rig.rest.len(), 6), 1.0, 0.0).unwrap();
        let mut seen = vec![false; rig.edges.len()];
        for (p, &e) in solver.edge_order.iter().enumerate() {
            assert!(!std::mem::replace(&mut seen[e as usize], true));
            let [a, b] = rig.edges[e as usize].map(|v| solver.vertex_position[v]);
            assert_eq!(solver.edge_ends[p], [a, b]);
        }
        assert!(solver.edge_ends.windows(2).all(|w| w[0][0].min(w[0][1]) <= w[1][0].min(w[1][1])), "edges sorted by their first end");
        assert_eq!(solver.windows.len(), 2);
        for (chunk, &[lo, len]) in solver.windows.iter().enumerate() {
            let ends = solver.edge_ends[chunk * EDGE_CHUNK..].iter().take(EDGE_CHUNK).flatten();
            assert!(ends.clone().all(|&p| p >= lo && p < lo + len));
            // A 70 × 70 grid: the window is the chunk's own vertices and about two rows more.
            assert!((len as usize) < EDGE_CHUNK / 3 + 4 * 70, "window {len}");
        }
        assert_eq!(order_key(&solver.edge_order), solver.order_key);
    }

    #[test]
    fn the_vector_passes_match_the_plain_passes_far_from_the_origin() {
        // Three chunks of edges (the last partial, not a multiple of 8), 300 units from the
        // origin, rows of 4 and of 6 bones (padded to 4 and 8 slots), one vertex without
        // bones; large random rotations, with and without stretched edges: the vector build
        // (where the CPU has AVX2 and FMA) against the plain one, to rounding.
        #[cfg(target_arch = "x86_64")]
        let vector = has_avx2() && has_fma();
        #[cfg(not(target_arch = "x86_64"))]
        let vector = false;
        for k in [4, 6] {
            let grid = grid_rig(92, 5, k);
            assert!(grid.edges.len() > 2 * EDGE_CHUNK && grid.edges.len() % 8 != 0);
            let mut weights = grid.weights.clone();
            weights[4321].clear();
            let rig = Rig { rest: grid.rest.iter().map(|p| [p[0] + 300.0, p[1] - 200.0, p[2] + 50.0]).collect(), edges: grid.edges.clone(), weights, n_bones: grid.n_bones };
            let ctrl = controls(rig.rest.len(), 8);
            let solver = PoissonTranslation::new(&rig.rest, &rig.edges, &rig.weights, rig.n_bones, &ctrl, 1.0, 0.0).unwrap();
            assert_eq!(solver.rows.width, k.div_ceil(4) * 4);
            let mut seed = 5u64 + k as u64;
            let (mut examples, mut rotations, mut xs) = (Vec::new(), Vec::new(), Vec::new());
            for l in 0..5 {
                let r = if l == 0 { vec![Matrix3::identity(); rig.n_bones] } else { random_rotations(rig.n_bones, &mut seed) };
                let t: Vec<Vector3<f64>> = (0..rig.n_bones).map(|_| Vector3::new(lcg(&mut seed), lcg(&mut seed), lcg(&mut seed))).collect();
                let p: Vec<Vec3> = skinned(&rig, &r, &t).into_iter().map(|q| [q.x * (1.0 + 0.03 * l as f64), q.y, q.z]).collect();
                xs.extend(ctrl.iter().flat_map(|&c| p[c]));
                examples.push(p);
                rotations.push(r);
            }
            let stretch = EdgeStretch::fit(&examples, &rotations, &xs, &solver).unwrap();
            let dim = xs.len() / 5;
            let x: Vec<f64> = (0..dim).map(|i| 0.4 * xs[dim + i] + 0.6 * xs[3 * dim + i]).collect();
            let c: Vec<Vec3> = x.chunks_exact(3).map(|q| [q[0], q[1], q[2]]).collect();
            let r = random_rotations(rig.n_bones, &mut seed);

            let (mut plain_frame, mut vector_frame) = (Vec::new(), Vec::new());
            solver.vertex_frame(&r, &mut plain_frame, false);
            solver.vertex_frame(&r, &mut vector_frame, vector);
            for (p, (a, b)) in plain_frame.iter().zip(&vector_frame).enumerate() {
                assert!(a.q.iter().zip(&b.q).all(|(x, y)| (x - y).abs() < 1e-14), "k {k} vertex {p}: {:?} vs {:?}", a.q, b.q);
            }
            let no_bones = solver.vertex_position[4321] as usize;
            assert_eq!(vector_frame[no_bones].q.map(f64::abs), [0.0; 4]);

            let near = |a: &[Vector3<f64>], b: &[Vector3<f64>], tol: f64, what: &str| {
                let size = b.iter().map(|t| t.norm()).fold(0.0, f64::max);
                let diff = a.iter().zip(b).map(|(p, q)| (p - q).norm()).fold(0.0, f64::max);
                assert!(size > 1e-3 && diff <= tol * size, "k {k} {what}: difference {diff:e} of {size:e}");
            };
            let target = |first: usize, out: &mut [Vector3<f64>]| {
                for (o, d) in out.iter_mut().zip(&solver.rest_edges[first..]) {
                    *o = Vector3::from(*d);
                }
            };
            let plain = solver.solve_with(&r, &c, None, None, false, target).unwrap();
            near(&solver.solve_with(&r, &c, None, None, vector, target).unwrap(), &plain, 1e-11, "rest edges");
            near(&solver.solve(&r, &c, None, None).unwrap(), &plain, 1e-11, "solve");
            // The stretch blend's f32 sums take another order in the vector build (one fused
            // chain a lane instead of a tree: 1e-7 of the stretch, relative).
            let plain = solver.solve_stretched_with(&r, &c, None, &stretch, &x, false).unwrap();
            near(&solver.solve_stretched_with(&r, &c, None, &stretch, &x, vector).unwrap(), &plain, 1e-7, "stretched edges");
            near(&solver.solve(&r, &c, None, Some(&stretch.predict(&x))).unwrap(), &plain, 1e-11, "predicted edges");
        }
    }

    #[test]
    fn the_fused_stretch_pass_matches_the_plain_solve() {
        // A 20 × 20 grid (1,121 edges: full blocks of 8 and a partial one), 16 bones, six
        // examples with large random bone rotations and stretch, far from the origin: the
        // fused residual pass (the vector build where the CPU has one) against the plain solve
        // of the predicted edges.
        let grid = grid_rig(20, 4, 4);
        let shifted = |s: f64| Rig { rest: grid.rest.iter().map(|p| [p[0] * s + 300.0, p[1] / s - 200.0, p[2] + 50.0]).collect(), edges: grid.edges.clone(), weights: grid.weights.clone(), n_bones: grid.n_bones };
        let rig = shifted(1.0);
        let ctrl = controls(rig.rest.len(), 6);
        let solver = PoissonTranslation::new(&rig.rest, &rig.edges, &rig.weights, rig.n_bones, &ctrl, 1.0, 0.0).unwrap();
        let mut seed = 3u64;
        let pose = |seed: &mut u64| -> (Vec<Matrix3<f64>>, Vec<Vector3<f64>>) {
            let r = (0..rig.n_bones).map(|_| Rotation3::from_euler_angles(3.0 * lcg(seed), 1.5 * lcg(seed), 3.0 * lcg(seed)).into_inner()).collect();
            let t = (0..rig.n_bones).map(|_| Vector3::new(lcg(seed), lcg(seed), lcg(seed))).collect();
            (r, t)
        };
        let (mut examples, mut rotations, mut xs) = (Vec::new(), Vec::new(), Vec::new());
        for l in 0..6 {
            let (r, t) = if l == 0 { (vec![Matrix3::identity(); rig.n_bones], vec![Vector3::zeros(); rig.n_bones]) } else { pose(&mut seed) };
            let p: Vec<Vec3> = skinned(&shifted(1.0 + 0.05 * l as f64), &r, &t).into_iter().map(Into::into).collect();
            xs.extend(ctrl.iter().flat_map(|&k| p[k]));
            examples.push(p);
            rotations.push(r);
        }
        let stretch = EdgeStretch::fit(&examples, &rotations, &xs, &solver).unwrap();
        let dim = xs.len() / 6;
        let x: Vec<f64> = (0..dim).map(|i| 0.5 * xs[2 * dim + i] + 0.5 * xs[4 * dim + i]).collect();
        let c: Vec<Vec3> = x.chunks_exact(3).map(|q| [q[0], q[1], q[2]]).collect();
        let (r, _) = pose(&mut seed);
        let fused = solver.solve_stretched(&r, &c, None, &stretch, &x).unwrap();
        let plain = solver.solve(&r, &c, None, Some(&stretch.predict(&x))).unwrap();
        let unstretched = solver.solve(&r, &c, None, None).unwrap();
        let (mut diff, mut effect) = (0.0f64, 0.0f64);
        for ((a, b), u) in fused.iter().zip(&plain).zip(&unstretched) {
            diff = diff.max((a - b).norm());
            effect = effect.max((b - u).norm());
        }
        // The stretch moves the bones (the test sees it), the two passes agree to the f32
        // rounding of the stretch sums (1e-7 of it, relative).
        assert!(effect > 1e-3 && diff < 1e-6 * effect, "difference {diff:e}, stretch effect {effect:e}");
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

    fn median_ms(mut t: Vec<f64>) -> f64 {
        t.sort_by(f64::total_cmp);
        t[t.len() / 2] * 1e3
    }

    /// The "translations" stage of synthesis at the paper's hand scale (§7: 50K vertices,
    /// ~150K edges, ~1,500 bones, 14 examples, 20 controls): the edge-stretch prediction
    /// followed by the Poisson solve, median over many frames.
    #[test]
    #[ignore]
    fn timing_translation_stage_hand_scale() {
        use crate::edge_stretch::EdgeStretch;
        let rig = grid_rig(224, 39, 8); // 50176 vertices, 149633 edges, 1521 bones
        let ctrl = controls(rig.rest.len(), 20);
        let solver = PoissonTranslation::new(&rig.rest, &rig.edges, &rig.weights, rig.n_bones, &ctrl, 3.0, 0.0).unwrap();
        let mut seed = 7;
        let n_examples = 14;
        let mut rotations = Vec::new();
        let mut examples = Vec::new();
        let mut xs = Vec::new();
        for _ in 0..n_examples {
            let rots: Vec<Matrix3<f64>> = (0..rig.n_bones)
                .map(|_| Rotation3::from_euler_angles(0.3 * lcg(&mut seed), 0.3 * lcg(&mut seed), 0.3 * lcg(&mut seed)).into_inner())
                .collect();
            let p: Vec<Vec3> = skinned(&rig, &rots, &vec![Vector3::zeros(); rig.n_bones])
                .iter()
                .map(|q| [q.x + 1e-3 * lcg(&mut seed), q.y + 1e-3 * lcg(&mut seed), q.z + 1e-3 * lcg(&mut seed)])
                .collect();
            xs.extend(ctrl.iter().flat_map(|&k| p[k]));
            examples.push(p);
            rotations.push(rots);
        }
        let stretch = EdgeStretch::fit(&examples, &rotations, &xs, &solver).unwrap();
        let rots: Vec<Matrix3<f64>> = (0..rig.n_bones)
            .map(|_| Rotation3::from_euler_angles(0.2 * lcg(&mut seed), 0.2 * lcg(&mut seed), 0.2 * lcg(&mut seed)).into_inner())
            .collect();
        let c: Vec<Vec3> = ctrl.iter().map(|&k| rig.rest[k]).collect();
        let x: Vec<f64> = (0..xs.len() / n_examples).map(|i| 0.5 * (xs[i] + xs[xs.len() / n_examples + i])).collect();
        let frames = 200;
        let (mut t_predict, mut t_solve, mut t_stage, mut t_plain, mut t_fused) = (vec![], vec![], vec![], vec![], vec![]);
        let mut acc = 0.0;
        for _ in 0..frames {
            let t0 = std::time::Instant::now();
            let s = stretch.predict(&x);
            let t1 = std::time::Instant::now();
            acc += solver.solve(&rots, &c, None, Some(&s)).unwrap()[0].x;
            let t2 = std::time::Instant::now();
            acc += solver.solve(&rots, &c, None, None).unwrap()[0].x;
            let t3 = std::time::Instant::now();
            acc += solver.solve_stretched(&rots, &c, None, &stretch, &x).unwrap()[0].x;
            t_fused.push(t3.elapsed().as_secs_f64());
            t_predict.push((t1 - t0).as_secs_f64());
            t_solve.push((t2 - t1).as_secs_f64());
            t_stage.push((t2 - t0).as_secs_f64());
            t_plain.push((t3 - t2).as_secs_f64());
        }
        println!(
            "translation stage #B={} #V={} #E={} #F={n_examples} #K={}: stage {:.2} ms = predict {:.2} ms + solve {:.2} ms; fused solve_stretched {:.2} ms (fastest {:.2} ms); plain solve {:.2} ms (fastest {:.2} ms) (median of {frames}; acc {acc:.6}, threads {})",
            rig.n_bones,
            rig.rest.len(),
            rig.edges.len(),
            ctrl.len(),
            median_ms(t_stage),
            median_ms(t_predict),
            median_ms(t_solve),
            median_ms(t_fused.clone()),
            t_fused.iter().cloned().fold(f64::MAX, f64::min) * 1e3,
            median_ms(t_plain.clone()),
            t_plain.iter().cloned().fold(f64::MAX, f64::min) * 1e3,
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
