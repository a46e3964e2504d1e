//! Pose-space edge stretch: what rotations cannot say about an edge (ours, beyond the paper).
//!
//! The Poisson translation solve (§6.1.3) asks every edge to be its rest vector rotated by
//! the blended bone rotation, `R̃_e d_e`. Skin that stretches or compresses (a face, a
//! joint) breaks that assumption, and the least-squares translations then compensate edge
//! by edge and drift: on the face set the paper's pipeline misses even its own training
//! poses by 2–5% of the bounding box with exact rotations. Here each training example `l`
//! contributes its own rest-frame edge, `s_e^l = R̃_e^{l −1} (x_a^l − x_b^l)` (its true edge
//! with its rotation removed), and a new pose asks for `R̃_e(c) s_e(c)` with
//! `s_e(c) = d_e + Σ_l β_l(c) (s_e^l − d_e)`: `β(c)` are Gaussian-RBF interpolation
//! coefficients over the examples' full control vectors, an affine combination that is
//! exact at every example and falls back to the mean stretch far from all of them.
//! Training poses are then reproduced up to the LBS fitting error.
//!
//! Storage `#F × #E × 3` 16-bit values (quantised per edge); per frame one RBF evaluation
//! and `O(#F·#E)` for the blend.

use crate::model_format::{Reader, Writer};
use crate::poisson_translation::{order_key, PoissonTranslation};
use crate::rbf::{RbfOptions, RbfRegressor};
use crate::regressor::Regressor;
use crate::{Error, Result, Vec3};
use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;

/// A fitted edge-stretch model for one rig.
pub struct EdgeStretch {
    /// Full control vector (3K) → blend coefficients over the #F examples.
    blend: RbfRegressor,
    /// The edge (file and [`PoissonTranslation::edges`] index) at each position of the
    /// layout below, #E: the translation solve's edge order ([`PoissonTranslation::edge_order`]),
    /// so that its edge pass streams the blocks in order. Everything below is by position.
    order: Vec<u32>,
    /// [`order_key`] of `order`.
    key: u64,
    /// Rest edge vectors `d_e`, #E.
    rest: Vec<Vector3<f64>>,
    /// The same in `f32`, in blocks of [`LANES`] edges, component-major (`[(e / LANES)·3·LANES
    /// + k·LANES + e % LANES]`, padding zero): the fused translation pass's `f32` lanes.
    rest32: Vec<f32>,
    /// #F.
    n_examples: usize,
    /// `s_e^l − d_e` quantised per edge, in blocks of [`LANES`] edges (lane = edge): edge
    /// `e`'s component `k` of example `l` is `scale[e] · quantised[(e / LANES)·3·F·LANES +
    /// (k·F + l)·LANES + e % LANES]` ([`Self::quantised_at`]); #E rounded up to [`LANES`] (the
    /// padding is zero). A frame streams it once, and each block is one vector
    /// multiply-add per example and component. 16 bits hold the stretch, a small
    /// correction to `d_e`, to 1/65,534 of the edge's largest one, at half the bytes a frame
    /// streams (and a quarter of the model file) of `f32`/`f64`.
    quantised: Vec<i16>,
    /// Per edge its quantisation step, `max_{l,k} |s_e^l − d_e|_k / 32,767`, #E.
    scale: Vec<f32>,
}

/// Edges per block, the lanes of the blend (and the grouping of each edge's sum over the
/// examples: example `l` goes to partial sum `l % LANES`, as the first model's per-edge
/// 8-lane dot product summed them, so results are unchanged bit for bit).
const LANES: usize = 8;

/// The largest quantised magnitude.
const Q_MAX: f64 = i16::MAX as f64;

impl EdgeStretch {
    /// Fits from `examples` (#F × #V), their bone rotations `rotations` (#F × #B, the
    /// fitted `example_from_rest` rotations), the control vector of each example
    /// (`controls_x`, #F × 3K row-major) and the rig's solve (for its edges, their order and
    /// `R̃_e`).
    pub fn fit(examples: &[Vec<Vec3>], rotations: &[Vec<Matrix3<f64>>], controls_x: &[f64], poisson: &PoissonTranslation) -> Result<Self> {
        let n = examples.len();
        if rotations.len() != n || n == 0 {
            return Err(Error::ShapeMismatch { what: "examples with bone rotations", expected: n, got: rotations.len() });
        }
        let identity: Vec<f64> = (0..n * n).map(|k| if k / n == k % n { 1.0 } else { 0.0 }).collect();
        let blend = RbfRegressor::fit(controls_x, &identity, n, RbfOptions::default())?;
        let edges = poisson.edges();
        let rest_pose = &examples[0];
        let rest: Vec<Vector3<f64>> = edges.iter().map(|&[a, b]| Vector3::from(rest_pose[a]) - Vector3::from(rest_pose[b])).collect();
        let ne = edges.len();
        let mut delta = vec![[0f64; 3]; n * ne];
        for (l, (ex, rot)) in examples.iter().zip(rotations).enumerate() {
            let r = poisson.edge_rotations(rot);
            let d: Vec<Vector3<f64>> = edges
                .par_iter()
                .zip(&r)
                .zip(&rest)
                .map(|((&[a, b], q), d0)| q.inverse_transform_vector(&(Vector3::from(ex[a]) - Vector3::from(ex[b]))) - d0)
                .collect();
            for (e, v) in d.iter().enumerate() {
                delta[e * n + l] = [v.x, v.y, v.z];
            }
        }
        Ok(Self::quantise(blend, rest, &delta, n, poisson.edge_order()))
    }

    /// The model from its edge-major deltas (`delta[e·n + l]`, #E × #F), laid out in `order`.
    fn quantise(blend: RbfRegressor, rest: Vec<Vector3<f64>>, delta: &[[f64; 3]], n: usize, order: &[u32]) -> Self {
        let ne = rest.len();
        let mut stored = vec![0i16; ne * 3 * n];
        let mut scale = vec![0f32; ne];
        stored.par_chunks_mut(3 * n).zip(scale.par_iter_mut()).enumerate().for_each(|(e, (q, step))| {
            let d = &delta[e * n..(e + 1) * n];
            let largest = d.iter().flatten().fold(0.0f64, |m, x| m.max(x.abs()));
            // The step is stored in f32: round it first so that quantising uses the same step.
            *step = (largest / Q_MAX) as f32;
            let h = *step as f64;
            if h > 0.0 {
                for (l, v) in d.iter().enumerate() {
                    for k in 0..3 {
                        q[k * n + l] = (v[k] / h).round().clamp(-Q_MAX, Q_MAX) as i16;
                    }
                }
            }
        });
        Self::from_stored(blend, &rest, &scale, &stored, n, order)
    }

    /// The model from the file's rest edges, steps and quantised deltas
    /// (`stored[(3e + k)·n + l]`, the file's edge order), laid out in `order` (a permutation
    /// of the #E edges).
    #[track_caller]
    fn from_stored(blend: RbfRegressor, rest: &[Vector3<f64>], scale: &[f32], stored: &[i16], n: usize, order: &[u32]) -> Self {
        let ne = rest.len();
        assert!(order.len() == ne && scale.len() == ne && stored.len() == 3 * ne * n, "edge stretch layout");
        let mut quantised = vec![0i16; ne.div_ceil(LANES) * LANES * 3 * n];
        quantised.par_chunks_mut(3 * n * LANES).enumerate().for_each(|(block, q)| {
            for lane in 0..LANES.min(ne - block * LANES) {
                let e = order[block * LANES + lane] as usize;
                for k in 0..3 {
                    for l in 0..n {
                        q[(k * n + l) * LANES + lane] = stored[(3 * e + k) * n + l];
                    }
                }
            }
        });
        let rest: Vec<Vector3<f64>> = order.iter().map(|&e| rest[e as usize]).collect();
        let mut rest32 = vec![0f32; ne.div_ceil(LANES) * 3 * LANES];
        for (p, d) in rest.iter().enumerate() {
            for k in 0..3 {
                rest32[(p / LANES) * 3 * LANES + k * LANES + p % LANES] = d[k] as f32;
            }
        }
        Self {
            blend,
            rest,
            rest32,
            scale: order.iter().map(|&e| scale[e as usize]).collect(),
            n_examples: n,
            quantised,
            key: order_key(order),
            order: order.to_vec(),
        }
    }

    /// The position of each edge (file order) in the layout.
    fn positions(&self) -> Vec<usize> {
        let mut position = vec![0usize; self.order.len()];
        for (p, &e) in self.order.iter().enumerate() {
            position[e as usize] = p;
        }
        position
    }

    /// The [`order_key`] of the layout's edge order.
    pub(crate) fn order_key(&self) -> u64 {
        self.key
    }

    /// The quantised component `k` of example `l` of the edge at position `e`.
    fn quantised_at(&self, e: usize, k: usize, l: usize) -> i16 {
        self.quantised[(e / LANES) * 3 * self.n_examples * LANES + (k * self.n_examples + l) * LANES + e % LANES]
    }

    /// #E.
    pub fn n_edges(&self) -> usize {
        self.rest.len()
    }

    /// The control vector's dimension, 3K.
    pub fn input_dim(&self) -> usize {
        self.blend.input_dim()
    }

    /// The predicted rest-frame edges `s_e(c)`, #E (the order of [`PoissonTranslation::edges`]),
    /// for the full control vector `x` (3K).
    pub fn predict(&self, x: &[f64]) -> Vec<Vector3<f64>> {
        let beta = self.coefficients(x);
        let mut laid_out = vec![Vector3::zeros(); self.rest.len()];
        laid_out.par_chunks_mut(4096).enumerate().for_each(|(chunk, out)| self.edges_into(chunk * 4096, &beta, out));
        let mut out = vec![Vector3::zeros(); self.rest.len()];
        for (s, &e) in laid_out.iter().zip(&self.order) {
            out[e as usize] = *s;
        }
        out
    }

    /// `β(c)` for the full control vector `x` (3K), in `f32` (#F).
    #[track_caller]
    pub(crate) fn coefficients(&self, x: &[f64]) -> Vec<f32> {
        self.blend.predict(x).iter().map(|&b| b as f32).collect()
    }

    /// `s_e = d_e + Σ_l β_l (s_e^l − d_e)` of the edges at positions `first..first + out.len()`
    /// of the layout (the solve's order), for the
    /// coefficients `beta` of [`Self::coefficients`]. On x86-64 CPUs with AVX2 the same
    /// arithmetic runs in 256-bit registers (the lanes and the order of every sum are fixed
    /// in the code, and nothing is fused, so both paths give bit-identical results).
    pub(crate) fn edges_into(&self, first: usize, beta: &[f32], out: &mut [Vector3<f64>]) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the running CPU supports AVX2, checked just above.
            return unsafe { self.edges_into_avx2(first, beta, out) };
        }
        self.edges_into_portable(first, beta, out)
    }

    /// # Safety
    /// The running CPU must support AVX2.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn edges_into_avx2(&self, first: usize, beta: &[f32], out: &mut [Vector3<f64>]) {
        self.edges_into_portable(first, beta, out)
    }

    #[inline(always)]
    fn edges_into_portable(&self, first: usize, beta: &[f32], out: &mut [Vector3<f64>]) {
        let n = self.n_examples;
        assert_eq!(beta.len(), n, "edge stretch: one coefficient per example");
        let end = first + out.len();
        assert!(end <= self.rest.len(), "edge stretch: edges out of range");
        let mut e = first;
        while e < end {
            let block = e / LANES;
            let q = &self.quantised[block * 3 * n * LANES..(block + 1) * 3 * n * LANES];
            let mut s = [[0.0f32; LANES]; 3];
            for (sk, rows) in s.iter_mut().zip(q.chunks_exact(n * LANES)) {
                // Partial sums p_i = Σ_{l ≡ i mod LANES} q_l β_l, in example order, then the
                // fixed tree over i: per lane, the sum of the former per-edge dot product.
                let mut p = [[0.0f32; LANES]; LANES];
                let (rc, bc) = (rows.chunks_exact(LANES * LANES), beta.chunks_exact(LANES));
                let (rr, br) = (rc.remainder(), bc.remainder());
                for (r8, b8) in rc.zip(bc) {
                    for ((pi, r), &b) in p.iter_mut().zip(r8.chunks_exact(LANES)).zip(b8) {
                        let r: &[i16; LANES] = r.try_into().expect("LANES values");
                        for lane in 0..LANES {
                            pi[lane] += r[lane] as f32 * b;
                        }
                    }
                }
                // The last examples: the same, fewer than LANES of them.
                for ((pi, r), &b) in p.iter_mut().zip(rr.chunks_exact(LANES)).zip(br) {
                    let r: &[i16; LANES] = r.try_into().expect("LANES values");
                    for lane in 0..LANES {
                        pi[lane] += r[lane] as f32 * b;
                    }
                }
                for lane in 0..LANES {
                    sk[lane] = ((p[0][lane] + p[1][lane]) + (p[2][lane] + p[3][lane])) + ((p[4][lane] + p[5][lane]) + (p[6][lane] + p[7][lane]));
                }
            }
            let stop = end.min((block + 1) * LANES);
            for i in e..stop {
                let lane = i % LANES;
                let v = Vector3::new(s[0][lane] as f64, s[1][lane] as f64, s[2][lane] as f64);
                out[i - first] = self.rest[i] + v * self.scale[i] as f64;
            }
            e = stop;
        }
    }

    /// `s_e` of the eight edges at positions `8·block..8·block + 8` (all of them edges), as
    /// [`Self::edges_into`] computes them but in `f32` and left in a register per component,
    /// lane = edge (the fused translation pass rotates them there): each lane's sum over the
    /// examples is one `f32` fused multiply-add chain in example order (a rounding difference
    /// from `edges_into`'s fixed tree of partial sums, `f32` both: within `1e-6` of the edge's
    /// largest stretch), then `d_e + h_e s` with `d_e` rounded to `f32` (`6e-8` of the edge).
    ///
    /// # Safety
    /// The running CPU must support AVX2 and FMA.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    pub(crate) unsafe fn block_f32_avx2(&self, block: usize, beta: &[f32]) -> [std::arch::x86_64::__m256; 3] {
        use std::arch::x86_64::*;
        let n = self.n_examples;
        assert!(beta.len() == n && (block + 1) * LANES <= self.rest.len(), "edge stretch: block out of range");
        // SAFETY (all loads): the block exists (asserted): `3·n·LANES` values, `3·LANES` rest
        // components and `LANES` scales.
        let q = unsafe { self.quantised.as_ptr().add(block * 3 * n * LANES) };
        let mut s = [_mm256_setzero_ps(); 3];
        let add = |s: &mut [__m256; 3], l: usize, b: __m256| {
            for (k, sk) in s.iter_mut().enumerate() {
                let v = _mm256_cvtepi16_epi32(unsafe { _mm_loadu_si128(q.add((k * n + l) * LANES) as *const __m128i) });
                *sk = _mm256_fmadd_ps(_mm256_cvtepi32_ps(v), b, *sk);
            }
        };
        // Two examples a step (fewer loop instructions; the same chain in example order).
        let pairs = beta.chunks_exact(2);
        let last = pairs.remainder();
        for (i, b) in pairs.enumerate() {
            add(&mut s, 2 * i, _mm256_set1_ps(b[0]));
            add(&mut s, 2 * i + 1, _mm256_set1_ps(b[1]));
        }
        if let [b] = last {
            add(&mut s, n - 1, _mm256_set1_ps(*b));
        }
        let scale = unsafe { _mm256_loadu_ps(self.scale.as_ptr().add(block * LANES)) };
        let rest = unsafe { self.rest32.as_ptr().add(block * 3 * LANES) };
        [0, 1, 2].map(|k| _mm256_fmadd_ps(s[k], scale, unsafe { _mm256_loadu_ps(rest.add(k * LANES)) }))
    }

    /// The quantised deltas in the file's order, `(3e + k)·F + l`.
    fn stored(&self) -> Vec<i16> {
        let n = self.n_examples;
        let position = self.positions();
        position.iter().flat_map(|&p| (0..3).flat_map(move |k| (0..n).map(move |l| self.quantised_at(p, k, l)))).collect()
    }

    pub(crate) fn write(&self, w: &mut Writer) {
        self.blend.write(w);
        // The file keeps the edges' own order: it does not depend on the solve's.
        let position = self.positions();
        w.f64s(b"ESRE", &position.iter().flat_map(|&p| self.rest[p].data.0[0]).collect::<Vec<_>>());
        w.f32s(b"ESSC", &position.iter().map(|&p| self.scale[p]).collect::<Vec<_>>());
        // Edge-major, without the blocks: the file does not depend on `LANES`.
        w.i16s(b"ESDQ", &self.stored());
    }

    /// Reads [`Self::write`]'s fields for `order.len()` edges, laid out in `order` (the
    /// solve's [`PoissonTranslation::edge_order`]); also the first model files' unquantised
    /// `f64` deltas (example-major), quantised on reading.
    pub(crate) fn read(r: &mut Reader, order: &[u32], n_examples: usize, control_dim: usize) -> Result<Self> {
        let n_edges = order.len();
        let bad = || Error::Format("model file is inconsistent: edge stretch model".into());
        let blend = RbfRegressor::read(r)?;
        if blend.input_dim() != control_dim || blend.output_dim() != n_examples {
            return Err(bad());
        }
        let flat = r.f64s(b"ESRE")?;
        if flat.len() != 3 * n_edges || flat.iter().any(|x| !x.is_finite()) {
            return Err(bad());
        }
        let rest: Vec<Vector3<f64>> = flat.chunks_exact(3).map(|c| Vector3::new(c[0], c[1], c[2])).collect();
        if r.next_is(b"ESDL") {
            let flat = r.f64s(b"ESDL")?;
            if flat.len() != 3 * n_edges * n_examples || flat.iter().any(|x| !x.is_finite()) {
                return Err(bad());
            }
            let mut delta = vec![[0f64; 3]; n_edges * n_examples];
            for (i, c) in flat.chunks_exact(3).enumerate() {
                let (l, e) = (i / n_edges, i % n_edges);
                delta[e * n_examples + l] = [c[0], c[1], c[2]];
            }
            return Ok(Self::quantise(blend, rest, &delta, n_examples, order));
        }
        let scale = r.f32s(b"ESSC")?;
        let stored = r.i16s(b"ESDQ")?;
        if n_examples == 0 || scale.len() != n_edges || scale.iter().any(|h| !(h.is_finite() && *h >= 0.0)) || stored.len() != 3 * n_edges * n_examples {
            return Err(bad());
        }
        Ok(Self::from_stored(blend, &rest, &scale, &stored, n_examples, order))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The first layout's per-edge sum: `Σ_i q_i b_i` over slices padded to [`LANES`], in
    /// `f32` lanes, then a fixed tree.
    fn dot(q: &[i16], b: &[f32]) -> f64 {
        let mut acc = [0.0f32; LANES];
        for (c, b) in q.chunks_exact(LANES).zip(b.chunks_exact(LANES)) {
            for i in 0..LANES {
                acc[i] += c[i] as f32 * b[i];
            }
        }
        (((acc[0] + acc[1]) + (acc[2] + acc[3])) + ((acc[4] + acc[5]) + (acc[6] + acc[7]))) as f64
    }

    /// A 4 × 3 grid in the plane, one bone, and `n` examples stretching it by different
    /// factors along x and y: edges change length, rotations stay the identity.
    fn stretched_grid(n: usize) -> (PoissonTranslation, Vec<Vec<Vec3>>, Vec<Vec<Matrix3<f64>>>, Vec<f64>) {
        let rest: Vec<Vec3> = (0..12).map(|i| [(i % 4) as f64, (i / 4) as f64, 0.0]).collect();
        let mut edges = Vec::new();
        for i in 0..12 {
            if i % 4 < 3 {
                edges.push([i, i + 1]);
            }
            if i / 4 < 2 {
                edges.push([i, i + 4]);
            }
        }
        let weights: Vec<Vec<(usize, f64)>> = vec![vec![(0, 1.0)]; 12];
        let controls = [0, 3, 8, 11];
        let poisson = PoissonTranslation::new(&rest, &edges, &weights, 1, &controls, 3.0, 0.0).unwrap();
        let mut examples = Vec::new();
        let mut xs = Vec::new();
        for l in 0..n {
            let (sx, sy) = (1.0 + 0.13 * l as f64, 1.0 - 0.07 * (l * l % 5) as f64);
            let p: Vec<Vec3> = rest.iter().map(|q| [sx * q[0], sy * q[1], 0.01 * l as f64 * q[0] * q[1]]).collect();
            xs.extend(controls.iter().flat_map(|&k| p[k]));
            examples.push(p);
        }
        (poisson, examples, vec![vec![Matrix3::identity()]; n], xs)
    }

    #[test]
    fn training_edges_are_reproduced_to_the_quantisation_step() {
        for n in [1, 5, 8, 11] {
            let (poisson, examples, rotations, xs) = stretched_grid(n);
            let stretch = EdgeStretch::fit(&examples, &rotations, &xs, &poisson).unwrap();
            let dim = xs.len() / n;
            for (l, ex) in examples.iter().enumerate() {
                let s = stretch.predict(&xs[l * dim..(l + 1) * dim]);
                for (e, &[a, b]) in poisson.edges().iter().enumerate() {
                    let truth = Vector3::from(ex[a]) - Vector3::from(ex[b]);
                    // RBF interpolation is exact up to its 1e-8 ridge; the 16-bit deltas to
                    // 1/65,534 of the largest stretch (here ≤ 1.3 edge lengths).
                    assert!((s[e] - truth).norm() < 1e-4, "n {n} example {l} edge {e}: {} vs {truth}", s[e]);
                }
            }
        }
    }

    #[test]
    fn the_vector_path_and_the_portable_path_agree_bit_for_bit() {
        let (poisson, examples, rotations, xs) = stretched_grid(11);
        let stretch = EdgeStretch::fit(&examples, &rotations, &xs, &poisson).unwrap();
        let dim = xs.len() / 11;
        let x: Vec<f64> = (0..dim).map(|i| 0.3 * xs[i] + 0.7 * xs[5 * dim + i] + 0.01).collect();
        let beta = stretch.coefficients(&x);
        let ne = stretch.n_edges();
        let (mut a, mut b) = (vec![Vector3::zeros(); ne - 1], vec![Vector3::zeros(); ne - 1]);
        stretch.edges_into(1, &beta, &mut a);
        stretch.edges_into_portable(1, &beta, &mut b);
        assert_eq!(a, b);
        let predicted = stretch.predict(&x);
        for (p, s) in a.iter().enumerate() {
            assert_eq!(predicted[stretch.order[p + 1] as usize], *s);
        }
    }

    #[test]
    fn the_register_blocks_match_the_blend() {
        // `block_f32_avx2` (one f32 fused chain per lane, the rest edge in f32) against
        // `edges_into` (the fixed tree, the rest edge in f64), far from the origin (a stretch
        // model sees only edge vectors, so the origin should not matter: it does not).
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            for n in [1, 5, 11, 17] {
                let (poisson, examples, rotations, xs) = stretched_grid(n);
                let far = |p: &Vec<Vec3>| p.iter().map(|q| [q[0] + 400.0, q[1] - 300.0, q[2] + 200.0]).collect::<Vec<_>>();
                let examples: Vec<Vec<Vec3>> = examples.iter().map(far).collect();
                let xs: Vec<f64> = xs.chunks_exact(3).flat_map(|q| [q[0] + 400.0, q[1] - 300.0, q[2] + 200.0]).collect();
                let stretch = EdgeStretch::fit(&examples, &rotations, &xs, &poisson).unwrap();
                let dim = xs.len() / n;
                let x: Vec<f64> = (0..dim).map(|i| 0.6 * xs[i] + 0.4 * xs[(n - 1) * dim + i] - 0.02).collect();
                let beta = stretch.coefficients(&x);
                let mut want = vec![Vector3::zeros(); stretch.n_edges()];
                stretch.edges_into(0, &beta, &mut want);
                for block in 0..stretch.n_edges() / LANES {
                    // SAFETY: AVX2 and FMA checked above.
                    let got = unsafe { stretch.block_f32_avx2(block, &beta) };
                    for (k, vk) in got.iter().enumerate() {
                        let mut lanes = [0.0f32; 8];
                        // SAFETY: eight f32 into an eight-element array.
                        unsafe { std::arch::x86_64::_mm256_storeu_ps(lanes.as_mut_ptr(), *vk) };
                        for (i, &g) in lanes.iter().enumerate() {
                            let e = block * LANES + i;
                            let stretch_size = stretch.scale[e] as f64 * Q_MAX * beta.iter().map(|b| b.abs() as f64).sum::<f64>();
                            let tol = 1e-6 * stretch_size + 1.2e-7 * (stretch.rest[e].norm() + stretch_size);
                            assert!((g as f64 - want[e][k]).abs() <= tol, "n {n} edge {e} component {k}: {g} vs {}", want[e][k]);
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn the_edge_blocks_give_the_bits_of_the_per_edge_dot_product() {
        // The first layout kept each edge's examples contiguous, padded to 8, and summed them
        // in 8 f32 lanes then a fixed tree; the blocks (lane = edge) must give the same bits.
        for n in [1, 5, 8, 11, 17] {
            let (poisson, examples, rotations, xs) = stretched_grid(n);
            let stretch = EdgeStretch::fit(&examples, &rotations, &xs, &poisson).unwrap();
            let dim = xs.len() / n;
            let x: Vec<f64> = (0..dim).map(|i| 0.6 * xs[i] + 0.4 * xs[(n - 1) * dim + i] - 0.02).collect();
            let beta = stretch.coefficients(&x);
            let padded = n.div_ceil(LANES) * LANES;
            let mut b = beta.clone();
            b.resize(padded, 0.0);
            let ne = stretch.n_edges();
            for first in [0, 3] {
                let mut got = vec![Vector3::zeros(); ne - first];
                stretch.edges_into(first, &beta, &mut got);
                for (e, g) in (first..ne).zip(&got) {
                    let mut s = [0.0f64; 3];
                    for (k, sk) in s.iter_mut().enumerate() {
                        let mut q = vec![0i16; padded];
                        for (l, v) in q.iter_mut().enumerate().take(n) {
                            *v = stretch.quantised_at(e, k, l);
                        }
                        *sk = dot(&q, &b);
                    }
                    let want = stretch.rest[e] + Vector3::from(s) * stretch.scale[e] as f64;
                    assert_eq!(*g, want, "n {n} edge {e}");
                }
            }
        }
    }

    #[test]
    fn write_read_round_trip_is_exact_and_the_first_format_still_reads() {
        let (poisson, examples, rotations, xs) = stretched_grid(6);
        let stretch = EdgeStretch::fit(&examples, &rotations, &xs, &poisson).unwrap();
        let mut w = Writer::new();
        stretch.write(&mut w);
        let bytes = w.finish();
        let mut r = Reader::new(&bytes).unwrap();
        let back = EdgeStretch::read(&mut r, poisson.edge_order(), 6, xs.len() / 6).unwrap();
        assert_eq!(back.quantised, stretch.quantised);
        assert_eq!(back.scale, stretch.scale);
        let x = &xs[xs.len() / 6..2 * xs.len() / 6];
        assert_eq!(back.predict(x), stretch.predict(x));

        // The first model files stored unquantised f64 deltas, example-major.
        let ne = poisson.edges().len();
        let mut w = Writer::new();
        stretch.blend.write(&mut w);
        let position = stretch.positions();
        w.f64s(b"ESRE", &position.iter().flat_map(|&p| stretch.rest[p].data.0[0]).collect::<Vec<_>>());
        let legacy: Vec<f64> = (0..6)
            .flat_map(|l| position.iter().flat_map(move |&p| (0..3).map(move |k| (p, k, l))))
            .map(|(p, k, l)| stretch.scale[p] as f64 * stretch.quantised_at(p, k, l) as f64)
            .collect();
        w.f64s(b"ESDL", &legacy);
        let bytes = w.finish();
        let old = EdgeStretch::read(&mut Reader::new(&bytes).unwrap(), poisson.edge_order(), 6, xs.len() / 6).unwrap();
        for (a, b) in old.predict(x).iter().zip(stretch.predict(x)) {
            assert!((a - b).norm() < 1e-4);
        }

        // Wrong counts are format errors, not panics.
        let mut r = Reader::new(&bytes).unwrap();
        let longer: Vec<u32> = (0..ne as u32 + 1).collect();
        assert!(matches!(EdgeStretch::read(&mut r, &longer, 6, xs.len() / 6), Err(Error::Format(_))));
    }
}
