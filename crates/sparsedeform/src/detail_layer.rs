//! The fine-scale layer (§5, §6.2, Eq. 4): per-vertex displacements along the normals of the
//! Loop-subdivided base, regressed from the control points by kernel CCA.
//!
//! Training, per example `f` (reference first, as in [`crate::model::Model`]):
//! 1. subdivide the low-res base `levels` times ([`LoopSubdivision`], the same operator at
//!    synthesis) and take its area-weighted vertex normals ([`VertexNormalsOperator`]);
//! 2. measure one scalar displacement `h_f,i` per subdivided vertex `i` along its normal to
//!    the detailed surface ([`crate::normal_displacement`]: directly when the detailed mesh
//!    has the subdivided topology, else by ray casting with a nearest-point fallback);
//! 3. fit one scalar kernel-CCA model per vertex from the full control vector ([`ScalarKcca`]:
//!    the kernel part is shared by all vertices, each vertex keeps its centred training
//!    displacements and one canonical gain).
//!
//! Synthesis (Eq. 4): `v_i = S(base)_i + h_i(c) n_i(S(base))`, every stage parallel.
//!
//! Storage per detailed vertex, `16 + 2F` bytes (`F` training examples): the mean
//! displacement, a quantisation step and two gains (`f32` each), and the centred training
//! displacements quantised to `i16` on that step (error at most half a step, `1.5e-5` of the
//! vertex's largest centred displacement). 44 bytes for 14 examples; at most 64 up to 24.
//! The same data give the two baselines of the paper's figures for free: the static map of
//! the reference pose (Fig. 8: `h_i = ȳ_i + y_c,i,0`) and the cascaded scheme (Fig. 7c:
//! the same regression driven by the predicted bone transforms instead of the controls,
//! with its own shared kernel part and gain).

use crate::kcca::KccaOptions;
use crate::loop_subdivision::LoopSubdivision;
use crate::mesh::{bounding_box, validate_faces, validate_points};
use crate::model_format::{Reader, Writer};
use crate::normal_displacement::{direct_displacements, ray_displacements, DetailSurface};
use crate::normals::VertexNormalsOperator;
use crate::scalar_kcca::ScalarKcca;
use crate::taubin_smoothing::TaubinOptions;
use crate::{BufferFrame, Error, Point4f, Result, Vec3};
use rayon::prelude::*;
use std::time::Instant;

/// Detailed vertices whose displacements are summed together: the lanes of the per-frame
/// dot products (two 4-wide `f64` vectors; each lane's sum runs over the examples in order,
/// exactly as the per-vertex sum of [`DetailLayer::displacements`]).
const BLOCK: usize = 8;

/// Detailed vertices per parallel work item of the synthesis (a multiple of [`BLOCK`]): the
/// normals operator's span.
const CHUNK: usize = crate::normals::SPAN;

/// Row-major (#V × F) quantised displacements in the blocked layout of `DetailLayer::quantised`.
fn blocked(row_major: &[i16], n: usize) -> Vec<i16> {
    let nv = row_major.len().checked_div(n).unwrap_or(0);
    let mut out = vec![0i16; nv.div_ceil(BLOCK) * BLOCK * n];
    for (i, row) in row_major.chunks_exact(n.max(1)).enumerate().take(nv) {
        let base = (i / BLOCK) * BLOCK * n + i % BLOCK;
        for (f, &q) in row.iter().enumerate() {
            out[base + f * BLOCK] = q;
        }
    }
    out
}

/// The most Loop levels of a detail layer (each multiplies the triangles by 4).
pub const MAX_DETAIL_LEVELS: usize = 2;

/// Which displacements are added at synthesis.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DetailMode {
    /// The paper: per-vertex kernel CCA from all control points (§6.2).
    Predicted,
    /// Baseline (Fig. 8): the reference pose's displacements, whatever the pose.
    Static,
    /// Baseline (Fig. 7c): regressed from the predicted bone transforms.
    Cascaded,
    /// No displacement: the subdivided base.
    None,
}

impl DetailMode {
    pub const ALL: [DetailMode; 4] = [DetailMode::Predicted, DetailMode::Static, DetailMode::Cascaded, DetailMode::None];

    pub fn name(self) -> &'static str {
        match self {
            DetailMode::Predicted => "predicted",
            DetailMode::Static => "static",
            DetailMode::Cascaded => "cascaded",
            DetailMode::None => "none",
        }
    }

    pub fn parse(s: &str) -> Result<Self> {
        DetailMode::ALL.into_iter().find(|m| m.name() == s).ok_or_else(|| {
            let names: Vec<&str> = DetailMode::ALL.iter().map(|m| m.name()).collect();
            Error::InvalidInput(format!("unknown detail mode {s:?}; choose one of {}", names.join(", ")))
        })
    }
}

/// A detailed example mesh: any topology.
#[derive(Debug, Clone, Copy)]
pub struct DetailMesh<'a> {
    pub vertices: &'a [Vec3],
    pub faces: &'a [[usize; 3]],
}

/// Where the detail of each example comes from.
#[derive(Debug, Clone)]
pub enum DetailSource<'a> {
    /// Separate high-res meshes, one per example, in the examples' order, in their frame.
    Meshes(Vec<DetailMesh<'a>>),
    /// The examples themselves: the base is each example smoothed (control points pinned),
    /// the detail what smoothing removed; the large-scale model is trained on the bases.
    Smooth(TaubinOptions),
}

/// Options of the fine-scale layer.
#[derive(Debug, Clone, Copy)]
pub struct DetailOptions {
    /// Loop levels of the base, 0..=2 (default 1).
    pub levels: usize,
    /// Kernel CCA options of the displacement models (default: width 2×, κ = 1e-3, as the
    /// bones).
    pub kcca: KccaOptions,
    /// Longest ray, as a fraction of the base's largest bounding-box side (default 0.05).
    pub max_ray_distance: f64,
    /// Shrink the regressed deviation from the mean displacement by the factor that
    /// minimises the leave-one-out error over the training examples (default true; false:
    /// the paper's plain regression). See [`loo_shrinkage`].
    pub shrinkage: bool,
}

impl Default for DetailOptions {
    fn default() -> Self {
        Self { levels: 1, kcca: KccaOptions { width_scale: 2.0, ..KccaOptions::default() }, max_ray_distance: 0.05, shrinkage: true }
    }
}

impl DetailOptions {
    /// Errors for an option out of range.
    pub fn validate(&self) -> Result<()> {
        if self.levels > MAX_DETAIL_LEVELS {
            return Err(Error::InvalidInput(format!("detail subdivision levels must be in 0..={MAX_DETAIL_LEVELS}, got {}", self.levels)));
        }
        if !(self.kcca.width_scale > 0.0 && self.kcca.width_scale.is_finite() && self.kcca.regularization >= 0.0 && self.kcca.regularization.is_finite()) {
            return Err(Error::InvalidInput("the detail KCCA width must be positive and its regularisation non-negative".into()));
        }
        if !(self.max_ray_distance > 0.0 && self.max_ray_distance.is_finite()) {
            return Err(Error::InvalidInput(format!("the ray length must be positive and finite, got {}", self.max_ray_distance)));
        }
        Ok(())
    }
}

/// How the displacements were measured at training.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ExtractionStats {
    /// Examples measured by direct difference (matching topology).
    pub direct: usize,
    /// Rays cast (two directions count once), over all ray-cast examples.
    pub rays: usize,
    /// Of those, points where both rays missed and the nearest point was used.
    pub fallbacks: usize,
}

/// Per-frame time of each detail stage, in seconds.
#[derive(Debug, Clone, Copy, Default)]
pub struct DetailTimes {
    /// Loop subdivision of the base.
    pub subdivide: f64,
    /// The normals of the subdivided base and the displacements along them: one pass.
    pub normals_and_displace: f64,
}

/// The trained fine-scale layer.
#[derive(Debug)]
pub struct DetailLayer {
    subdivision: LoopSubdivision,
    normals: VertexNormalsOperator,
    n_examples: usize,
    /// Per detailed vertex (#V_fine each): mean displacement, quantisation step, gain from
    /// the controls, gain from the bones.
    mean: Vec<f32>,
    step: Vec<f32>,
    gain: Vec<f32>,
    cascaded_gain: Vec<f32>,
    /// Centred training displacements in steps (example 0: the reference), blocked for the
    /// per-frame dot products: vertex `i`'s example `f` is at
    /// `(i / BLOCK)·BLOCK·F + f·BLOCK + i % BLOCK` ([`Self::quantised_at`]), #V_fine rounded up
    /// to [`BLOCK`] (the padding is zero) × F. The model file stores them row-major.
    quantised: Vec<i16>,
    controls: ScalarKcca,
    /// The cascaded scheme's regression over bone transforms (bone methods only).
    bones: Option<ScalarKcca>,
    /// Leave-one-out shrinkage `s ∈ [0, 1]` of the predicted (`.0`) and cascaded (`.1`)
    /// deviations from the mean displacement (ours; 1 is the paper's plain regression).
    shrink: (f64, f64),
    /// Smoothing of the `Smooth` source (None: separate high-res meshes).
    smoothing: Option<TaubinOptions>,
    stats: ExtractionStats,
    /// The per-frame subdivided base (#V_fine) in `f32` in the base's bounding-box frame
    /// ([`BufferFrame::of_points`]), padded (the normals gather one aligned load a neighbour, at half the bytes of
    /// `f64`), reused so that a frame does not page-fault fresh megabytes; a concurrent call
    /// finds it taken and allocates its own.
    scratch: std::sync::Mutex<Vec<Point4f>>,
}

/// A frame's weights over the training examples and the per-vertex gains (None: gain 1).
type FrameWeights<'a> = (Vec<f64>, Option<&'a [f32]>);

impl DetailLayer {
    /// Trains the layer.
    ///
    /// - `bases`: #F low-res bases (#V each, faces `faces`), reference first;
    /// - `targets`: #F detailed meshes in the same frames;
    /// - `control_x`: F × dc inputs of the predicted mode (the control vectors);
    /// - `bone_x`: F × db inputs of the cascaded mode (bone transforms), if any;
    /// - `smoothing`: recorded for the `Smooth` source.
    pub fn fit(
        bases: &[Vec<Vec3>],
        faces: &[[usize; 3]],
        targets: &[DetailMesh],
        control_x: &[f64],
        bone_x: Option<&[f64]>,
        smoothing: Option<TaubinOptions>,
        options: &DetailOptions,
    ) -> Result<Self> {
        options.validate()?;
        let n = bases.len();
        if n == 0 {
            return Err(Error::InvalidInput("the detail layer needs at least one example".into()));
        }
        if targets.len() != n {
            return Err(Error::ShapeMismatch { what: "detail meshes (one per example)", expected: n, got: targets.len() });
        }
        let nv = bases[0].len();
        validate_faces(faces, nv)?;
        for (f, t) in targets.iter().enumerate() {
            validate_faces(t.faces, t.vertices.len()).map_err(|e| Error::InvalidInput(format!("detail mesh {f}: {e}")))?;
            validate_points("detail vertex", t.vertices).map_err(|e| Error::InvalidInput(format!("detail mesh {f}: {e}")))?;
        }
        let subdivision = LoopSubdivision::new(faces, nv, options.levels)?;
        let normals = VertexNormalsOperator::new(subdivision.fine_faces(), subdivision.n_fine())?;
        let nf = subdivision.n_fine();
        let mut stats = ExtractionStats::default();
        let mut h: Vec<Vec<f64>> = Vec::with_capacity(n);
        for (f, (base, target)) in bases.iter().zip(targets).enumerate() {
            if base.len() != nv {
                return Err(Error::InvalidInput(format!("example {f} has {} vertices, the reference has {nv}", base.len())));
            }
            let fine = subdivision.apply(base);
            let nrm = normals.compute(&fine);
            if target.vertices.len() == nf && target.faces == subdivision.fine_faces() {
                h.push(direct_displacements(&fine, &nrm, target.vertices)?);
                stats.direct += 1;
            } else {
                let (lo, hi) = bounding_box(base);
                let side = (0..3).map(|k| hi[k] - lo[k]).fold(0.0, f64::max);
                let surface = DetailSurface::new(target.vertices, target.faces).map_err(|e| Error::InvalidInput(format!("detail mesh {f}: {e}")))?;
                let d = ray_displacements(&fine, &nrm, &surface, options.max_ray_distance * side);
                stats.rays += nf;
                stats.fallbacks += d.fallbacks;
                h.push(d.values);
            }
        }
        let controls = ScalarKcca::fit(control_x, n, &options.kcca)?;
        let bones = bone_x.map(|x| ScalarKcca::fit(x, n, &options.kcca)).transpose()?;
        let shrink = if options.shrinkage {
            (loo_shrinkage(&h, control_x, &options.kcca)?, bone_x.map(|x| loo_shrinkage(&h, x, &options.kcca)).transpose()?.unwrap_or(1.0))
        } else {
            (1.0, 1.0)
        };
        let per_vertex: Vec<(f32, f32, f32, f32, Vec<i16>)> = (0..nf)
            .into_par_iter()
            .with_min_len(1024)
            .map(|i| {
                let y: Vec<f64> = (0..n).map(|f| h[f][i]).collect();
                let mean = y.iter().sum::<f64>() / n as f64;
                let mean32 = mean as f32;
                let yc: Vec<f64> = y.iter().map(|v| v - mean32 as f64).collect();
                let amax = yc.iter().fold(0.0f64, |a, v| a.max(v.abs()));
                let step = (amax / i16::MAX as f64) as f32;
                let q: Vec<i16> = if step > 0.0 { yc.iter().map(|v| (v / step as f64).round().clamp(-32767.0, 32767.0) as i16).collect() } else { vec![0; n] };
                // Gains are fitted to the values as stored, so training poses are reproduced
                // from the quantised data.
                let deq: Vec<f64> = q.iter().map(|&v| v as f64 * step as f64).collect();
                let c = deq.iter().sum::<f64>() / n as f64;
                let deq_c: Vec<f64> = deq.iter().map(|v| v - c).collect();
                let g = controls.gain(&deq_c) as f32;
                let gb = bones.as_ref().map_or(0.0, |b| b.gain(&deq_c) as f32);
                (mean32, step, g, gb, q)
            })
            .collect();
        let mut layer = Self {
            subdivision,
            normals,
            n_examples: n,
            mean: Vec::with_capacity(nf),
            step: Vec::with_capacity(nf),
            gain: Vec::with_capacity(nf),
            cascaded_gain: Vec::with_capacity(nf),
            quantised: Vec::with_capacity(nf * n),
            controls,
            bones,
            shrink,
            smoothing,
            stats,
            scratch: Default::default(),
        };
        for (m, s, g, gb, q) in per_vertex {
            layer.mean.push(m);
            layer.step.push(s);
            layer.gain.push(g);
            layer.cascaded_gain.push(gb);
            layer.quantised.extend_from_slice(&q);
        }
        layer.quantised = blocked(&layer.quantised, n);
        Ok(layer)
    }

    /// Loop levels.
    pub fn levels(&self) -> usize {
        self.subdivision.levels()
    }

    /// #V_fine, the detailed vertices.
    pub fn n_detailed(&self) -> usize {
        self.subdivision.n_fine()
    }

    /// The detailed triangles, 4^levels × #T.
    pub fn faces(&self) -> &[[usize; 3]] {
        self.subdivision.fine_faces()
    }

    /// The smoothing of the `Smooth` source, or None for separate detail meshes.
    pub fn smoothing(&self) -> Option<TaubinOptions> {
        self.smoothing
    }

    pub fn stats(&self) -> ExtractionStats {
        self.stats
    }

    /// Whether the cascaded mode is available (the large-scale model has bones).
    pub fn has_cascaded(&self) -> bool {
        self.bones.is_some()
    }

    /// The leave-one-out shrinkage of the predicted and the cascaded modes (1, 1 without).
    pub fn shrinkage(&self) -> (f64, f64) {
        self.shrink
    }

    /// Bytes of per-vertex model data per detailed vertex (`16 + 2F`); the shared kernel
    /// parts add a few KB per model.
    pub fn bytes_per_vertex(&self) -> usize {
        16 + 2 * self.n_examples
    }

    /// Bytes of the per-frame operators rebuilt from the topology when a model is loaded
    /// (the subdivision stencils and the normals' fans; not in the model file).
    pub fn operator_bytes(&self) -> usize {
        self.subdivision.bytes() + self.normals.bytes()
    }

    /// Bytes a detailed frame reads or writes once each: the per-vertex model data, the
    /// operators as a frame reads them ([`LoopSubdivision::frame_bytes`], the normals' groups
    /// of [`VertexNormalsOperator::frame_bytes`]), the base (#V × 24), the kept subdivided buffer
    /// (#V_fine × 16, [`Point4f`]) and the output (#V_fine × 24).
    pub fn frame_bytes(&self) -> usize {
        let nf = self.n_detailed();
        self.bytes_per_vertex() * nf + self.subdivision.frame_bytes() + self.normals.frame_bytes() + 24 * self.subdivision.n_coarse() + (16 + 24) * nf
    }

    /// The shared per-frame part of `mode`'s displacements: weights over the training
    /// examples (`n`) and the per-vertex gains (None: static, gain 1). `None` for no detail.
    fn frame_weights(&self, mode: DetailMode, control_x: &[f64], bone_x: Option<&[f64]>) -> Result<Option<FrameWeights<'_>>> {
        Ok(self.blend_weights(mode, control_x, bone_x)?.map(|w| (w, self.mode_gains(mode))))
    }

    /// The per-vertex gains of `mode` (None: gain 1, the static and no-detail modes).
    fn mode_gains(&self, mode: DetailMode) -> Option<&[f32]> {
        match mode {
            DetailMode::Predicted => Some(&self.gain[..]),
            DetailMode::Cascaded => Some(&self.cascaded_gain[..]),
            DetailMode::Static | DetailMode::None => None,
        }
    }

    /// `mode`'s per-frame weights over the #F training examples, after the shrinkage (the
    /// blend-shape weights of [`Self::blend_shape_basis`]); `None` for [`DetailMode::None`].
    /// `control_x`: the control vector (3K); `bone_x`: the cascaded mode's bone features.
    pub fn blend_weights(&self, mode: DetailMode, control_x: &[f64], bone_x: Option<&[f64]>) -> Result<Option<Vec<f64>>> {
        let n = self.n_examples;
        Ok(match mode {
            DetailMode::None => None,
            DetailMode::Static => {
                let mut w = vec![0.0; n];
                w[0] = 1.0;
                Some(w)
            }
            DetailMode::Predicted => {
                if control_x.len() != self.controls.input_dim() {
                    return Err(Error::ShapeMismatch { what: "detail control input", expected: self.controls.input_dim(), got: control_x.len() });
                }
                let mut w = vec![0.0; n];
                self.controls.weights_into(control_x, &mut w);
                w.iter_mut().for_each(|v| *v *= self.shrink.0);
                Some(w)
            }
            DetailMode::Cascaded => {
                let bones = self.bones.as_ref().ok_or_else(|| Error::InvalidInput("the cascaded detail mode needs a bone method (this model's large-scale layer has no bones)".into()))?;
                let x = bone_x.ok_or_else(|| Error::InvalidInput("the cascaded detail mode needs the predicted bone transforms".into()))?;
                if x.len() != bones.input_dim() {
                    return Err(Error::ShapeMismatch { what: "cascaded detail input", expected: bones.input_dim(), got: x.len() });
                }
                let mut w = vec![0.0; n];
                bones.weights_into(x, &mut w);
                w.iter_mut().for_each(|v| *v *= self.shrink.1);
                Some(w)
            }
        })
    }

    /// Vertex `i`'s quantised centred displacement of example `f`.
    #[inline]
    fn quantised_at(&self, i: usize, f: usize) -> i16 {
        self.quantised[(i / BLOCK) * BLOCK * self.n_examples + f * BLOCK + i % BLOCK]
    }

    /// The quantised displacements row-major (#V_fine × F), as the model file stores them.
    pub fn quantised_row_major(&self) -> Vec<i16> {
        let n = self.n_examples;
        (0..self.n_detailed()).flat_map(|i| (0..n).map(move |f| self.quantised_at(i, f))).collect()
    }

    /// Displacement of detailed vertex `i` given [`Self::frame_weights`].
    #[inline]
    fn displacement(&self, i: usize, weights: &[f64], gains: Option<&[f32]>) -> f64 {
        let mut s = 0.0;
        for (f, &wi) in weights.iter().enumerate() {
            s += self.quantised_at(i, f) as f64 * wi;
        }
        let g = gains.map_or(1.0, |g| g[i] as f64);
        self.mean[i] as f64 + g * self.step[i] as f64 * s
    }

    /// The displacement of every detailed vertex (#V_fine) for `mode`, given the inputs of
    /// the predicted (`control_x`) and cascaded (`bone_x`) modes.
    pub fn displacements(&self, mode: DetailMode, control_x: &[f64], bone_x: Option<&[f64]>) -> Result<Vec<f64>> {
        Ok(match self.frame_weights(mode, control_x, bone_x)? {
            None => vec![0.0; self.n_detailed()],
            Some((w, g)) => (0..self.n_detailed()).into_par_iter().with_min_len(4096).map(|i| self.displacement(i, &w, g)).collect(),
        })
    }

    /// Eq. (4): subdivides `base` (#V), recomputes normals and adds the displacements of
    /// `mode`; the detailed vertices (#V_fine) and the time of each stage.
    pub fn synthesize(&self, base: &[Vec3], mode: DetailMode, control_x: &[f64], bone_x: Option<&[f64]>) -> Result<(Vec<Vec3>, DetailTimes)> {
        if base.len() != self.subdivision.n_coarse() {
            return Err(Error::ShapeMismatch { what: "base vertex count", expected: self.subdivision.n_coarse(), got: base.len() });
        }
        let weights = self.blend_weights(mode, control_x, bone_x)?;
        self.synthesize_weighted(base, mode, weights.as_deref())
    }

    /// Eq. (4) from `mode`'s per-frame weights ([`Self::blend_weights`], #F; None: no
    /// displacement): subdivides `base` (#V), recomputes normals, displaces.
    pub fn synthesize_weighted(&self, base: &[Vec3], mode: DetailMode, weights: Option<&[f64]>) -> Result<(Vec<Vec3>, DetailTimes)> {
        let mut out = vec![[0.0; 3]; self.n_detailed()];
        let (times, _) = self.synthesize_weighted_into(base, mode, weights, &mut out)?;
        Ok((out, times))
    }

    /// [`Self::synthesize_weighted`] into `out` (#V_fine, e.g. the caller's array), and
    /// whether every coordinate written is finite (checked in the same pass).
    pub(crate) fn synthesize_weighted_into(&self, base: &[Vec3], mode: DetailMode, weights: Option<&[f64]>, out: &mut [Vec3]) -> Result<(DetailTimes, bool)> {
        if base.len() != self.subdivision.n_coarse() {
            return Err(Error::ShapeMismatch { what: "base vertex count", expected: self.subdivision.n_coarse(), got: base.len() });
        }
        if out.len() != self.n_detailed() {
            return Err(Error::ShapeMismatch { what: "detailed output vertex count", expected: self.n_detailed(), got: out.len() });
        }
        if let Some(w) = weights {
            if w.len() != self.n_examples {
                return Err(Error::ShapeMismatch { what: "detail blend weights", expected: self.n_examples, got: w.len() });
            }
        }
        let weights = weights.map(|w| (w, self.mode_gains(mode)));
        let mut times = DetailTimes::default();
        let t0 = Instant::now();
        let Some((w, gains)) = weights else {
            self.subdivision.apply_into(base, BufferFrame::IDENTITY, out);
            times.subdivide = t0.elapsed().as_secs_f64();
            let finite = out.par_iter().all(|q| q.iter().all(|x| x.is_finite()));
            return Ok((times, finite));
        };
        // The subdivided base goes to a buffer kept between frames (a fresh one would cost a
        // page fault per 4 KiB); the detailed mesh is then written once, by one pass that
        // takes each vertex's normal from its neighbours in that buffer and displaces it.
        // The buffer is `f32` in the base's bounding-box frame (its centre, a power of two
        // near its side): the subdivided points lie in that box (each is a convex
        // combination of base vertices), so each coordinate is within 2^-25 of the box's
        // side, up to the power of two, of its `f64` value (the error budget is in
        // `docs/performance.md`, fifth round).
        let frame = BufferFrame::of_points(base);
        let mut own = Vec::new();
        let mut guard = self.scratch.try_lock().ok();
        let fine = guard.as_deref_mut().unwrap_or(&mut own);
        fine.resize(self.n_detailed(), Point4f::default());
        self.subdivision.apply_into(base, frame, fine);
        times.subdivide = t0.elapsed().as_secs_f64();
        let t1 = Instant::now();
        let fine = &fine[..];
        let finite = out.par_chunks_mut(CHUNK).enumerate().map(|(c, out)| self.displace_chunk(c * CHUNK, fine, frame, w, gains, out)).reduce(|| true, |a, b| a && b);
        times.normals_and_displace = t1.elapsed().as_secs_f64();
        Ok((times, finite))
    }

    /// The detailed vertices `first..first + out.len()` (`first` a multiple of [`CHUNK`]):
    /// their displacements, then each one's fan normal in `fine` and the displacement along
    /// it ([`VertexNormalsOperator::displace_span`]); whether all are finite.
    fn displace_chunk(&self, first: usize, fine: &[Point4f], frame: BufferFrame, w: &[f64], gains: Option<&[f32]>, out: &mut [Vec3]) -> bool {
        let mut h = [0.0f64; CHUNK];
        let h = &mut h[..out.len()];
        self.chunk_displacements(first, w, gains, h);
        self.normals.displace_span(first / CHUNK, fine, frame, h, out)
    }

    /// The displacements of the detailed vertices `first..first + h.len()` (`first` a multiple
    /// of [`BLOCK`]), a block of [`BLOCK`] at a time. On x86-64 CPUs with AVX2 and FMA the
    /// block's sum over the examples goes eight vertices a register in `f32` (the weights
    /// rounded to `f32`: within (F + 2) · 2^-24 of Σ |q w| steps, at most (F + 2) · 0.002 · Σ |w| of a
    /// step against the half step of the quantisation), then `mean + gain · step · s` in
    /// `f64`; the plain build gives the bits of [`Self::displacement`].
    fn chunk_displacements(&self, first: usize, w: &[f64], gains: Option<&[f32]>, h: &mut [f64]) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            // SAFETY: the running CPU supports AVX2 and FMA, checked just above.
            return unsafe { self.chunk_displacements_avx2(first, w, gains, h) };
        }
        self.chunk_displacements_portable(first, w, gains, h)
    }

    fn chunk_displacements_portable(&self, first: usize, w: &[f64], gains: Option<&[f32]>, h: &mut [f64]) {
        debug_assert_eq!(first % BLOCK, 0);
        let n = self.n_examples;
        // As the vector build: a short weight vector is a caller's error, not fewer examples.
        assert!(w.len() >= n, "detail weights");
        for (b, h) in h.chunks_mut(BLOCK).enumerate() {
            let i0 = first + b * BLOCK;
            // The block's 8 sums, lane by lane in example order (as `displacement`).
            let mut s = [0.0f64; BLOCK];
            for (q, &wf) in self.quantised[i0 * n..(i0 + BLOCK) * n].chunks_exact(BLOCK).zip(w) {
                let q: &[i16; BLOCK] = q.try_into().expect("BLOCK values");
                for k in 0..BLOCK {
                    s[k] += q[k] as f64 * wf;
                }
            }
            for (k, d) in h.iter_mut().enumerate() {
                let i = i0 + k;
                let g = gains.map_or(1.0, |g| g[i] as f64);
                *d = self.mean[i] as f64 + g * self.step[i] as f64 * s[k];
            }
        }
    }

    /// # Safety
    /// The running CPU must support AVX2 and FMA.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn chunk_displacements_avx2(&self, first: usize, w: &[f64], gains: Option<&[f32]>, h: &mut [f64]) {
        use std::arch::x86_64::*;
        debug_assert_eq!(first % BLOCK, 0);
        let n = self.n_examples;
        let nf = self.n_detailed();
        assert!(w.len() >= n && (first + h.len()).div_ceil(BLOCK) * BLOCK * n <= self.quantised.len(), "detail blocks");
        assert!(first + h.len() <= nf && self.mean.len() == nf && self.step.len() == nf && gains.is_none_or(|g| g.len() == nf), "detail vertices");
        for (b, h) in h.chunks_mut(BLOCK).enumerate() {
            let i0 = first + b * BLOCK;
            let q = self.quantised.as_ptr().add(i0 * n);
            let mut s8 = _mm256_setzero_ps();
            for (f, &wf) in w.iter().enumerate().take(n) {
                // SAFETY: block `i0 / BLOCK` of the quantised values exists (asserted above).
                let v = _mm256_cvtepi32_ps(_mm256_cvtepi16_epi32(unsafe { _mm_loadu_si128(q.add(f * BLOCK) as *const __m128i) }));
                s8 = _mm256_fmadd_ps(v, _mm256_set1_ps(wf as f32), s8);
            }
            let (s0, s1) = (_mm256_cvtps_pd(_mm256_castps256_ps128(s8)), _mm256_cvtps_pd(_mm256_extractf128_ps::<1>(s8)));
            if h.len() == BLOCK {
                // d = mean + (gain · step) · s, eight vertices of `f32` data at once.
                // SAFETY: vertices i0..i0 + 8 exist (a full block), eight f64 into `h`.
                unsafe {
                    let wide = |v: &[f32]| {
                        let x = _mm256_loadu_ps(v.as_ptr().add(i0));
                        (_mm256_cvtps_pd(_mm256_castps256_ps128(x)), _mm256_cvtps_pd(_mm256_extractf128_ps::<1>(x)))
                    };
                    let (m0, m1) = wide(&self.mean);
                    let (mut c0, mut c1) = wide(&self.step);
                    if let Some(g) = gains {
                        let (g0, g1) = wide(g);
                        (c0, c1) = (_mm256_mul_pd(g0, c0), _mm256_mul_pd(g1, c1));
                    }
                    _mm256_storeu_pd(h.as_mut_ptr(), _mm256_fmadd_pd(c0, s0, m0));
                    _mm256_storeu_pd(h.as_mut_ptr().add(4), _mm256_fmadd_pd(c1, s1, m1));
                }
                continue;
            }
            let mut s = [0.0f64; BLOCK];
            // SAFETY: eight f64 into an eight-element array.
            unsafe {
                _mm256_storeu_pd(s.as_mut_ptr(), s0);
                _mm256_storeu_pd(s.as_mut_ptr().add(4), s1);
            }
            for (k, d) in h.iter_mut().enumerate() {
                let i = i0 + k;
                let g = gains.map_or(1.0, |g| g[i] as f64);
                *d = (g * self.step[i] as f64).mul_add(s[k], self.mean[i] as f64);
            }
        }
    }

    /// Appends the layer to a model file payload.
    pub(crate) fn write(&self, w: &mut Writer) {
        w.u64(b"DLVL", self.levels() as u64);
        w.u64(b"DNEX", self.n_examples as u64);
        match self.smoothing {
            Some(t) => {
                w.u64(b"DSMO", t.iterations as u64 + 1);
                w.f64(b"DSML", t.lambda);
                w.f64(b"DSMM", t.mu);
                w.u64(b"DSMN", t.normal_only as u64);
            }
            None => {
                w.u64(b"DSMO", 0);
                w.f64(b"DSML", 0.0);
                w.f64(b"DSMM", 0.0);
                w.u64(b"DSMN", 0);
            }
        }
        w.usizes(b"DSTA", &[self.stats.direct, self.stats.rays, self.stats.fallbacks]);
        w.f32s(b"DMEA", &self.mean);
        w.f32s(b"DSTP", &self.step);
        w.f32s(b"DGAI", &self.gain);
        w.f32s(b"DGAB", &self.cascaded_gain);
        w.i16s(b"DQNT", &self.quantised_row_major());
        w.f64s(b"DSHR", &[self.shrink.0, self.shrink.1]);
        self.controls.write(w);
        w.u64(b"DBON", self.bones.is_some() as u64);
        if let Some(b) = &self.bones {
            b.write(w);
        }
    }

    /// Reads a layer written by [`Self::write`] for a base of `n_vertices` vertices and
    /// `faces`, `n_examples` training examples, control inputs of dimension `control_dim`
    /// and, for bone methods, bone inputs of dimension `bone_dim`.
    pub(crate) fn read(r: &mut Reader, faces: &[[usize; 3]], n_vertices: usize, n_examples: usize, control_dim: usize, bone_dim: Option<usize>) -> Result<Self> {
        let bad = |what: &str| Error::Format(format!("model file: the detail layer has {what}"));
        let levels = r.usize(b"DLVL")?;
        if levels > MAX_DETAIL_LEVELS {
            return Err(bad("an impossible subdivision level"));
        }
        let n = r.usize(b"DNEX")?;
        if n != n_examples {
            return Err(bad("a different example count than the model"));
        }
        let smo = r.usize(b"DSMO")?;
        let (lambda, mu) = (r.f64(b"DSML")?, r.f64(b"DSMM")?);
        let normal_only = match r.u64(b"DSMN")? {
            0 => false,
            1 => true,
            _ => return Err(bad("a bad smoothing flag")),
        };
        let smoothing = if smo == 0 {
            None
        } else {
            let t = TaubinOptions { iterations: smo - 1, lambda, mu, normal_only };
            t.validate().map_err(|e| Error::Format(format!("model file: the detail layer's smoothing: {e}")))?;
            Some(t)
        };
        let st = r.usizes(b"DSTA")?;
        if st.len() != 3 {
            return Err(bad("bad extraction statistics"));
        }
        let stats = ExtractionStats { direct: st[0], rays: st[1], fallbacks: st[2] };
        let mean = r.f32s(b"DMEA")?;
        let step = r.f32s(b"DSTP")?;
        let gain = r.f32s(b"DGAI")?;
        let cascaded_gain = r.f32s(b"DGAB")?;
        let quantised = r.i16s(b"DQNT")?;
        let sh = r.f64s(b"DSHR")?;
        if sh.len() != 2 || sh.iter().any(|v| !(0.0..=1.0).contains(v)) {
            return Err(bad("a shrinkage outside [0, 1]"));
        }
        let shrink = (sh[0], sh[1]);
        let controls = ScalarKcca::read(r)?;
        let has_bones = r.u64(b"DBON")?;
        let bones = match has_bones {
            0 => None,
            1 => Some(ScalarKcca::read(r)?),
            _ => return Err(bad("a bad cascaded flag")),
        };
        // Subdividing costs memory in proportion to the fine triangles, so check first that the
        // file holds per-vertex arrays for about that many vertices (a triangle mesh has at
        // most about twice as many triangles as vertices; ×4 leaves room for any genus).
        let fine_triangles = faces.len().checked_mul(1 << (2 * levels)).ok_or_else(|| bad("an impossible size"))?;
        if fine_triangles / 4 > mean.len() + 16 {
            return Err(bad("per-vertex arrays of the wrong length"));
        }
        let subdivision = LoopSubdivision::new(faces, n_vertices, levels).map_err(|e| Error::Format(format!("model file: detail subdivision: {e}")))?;
        let nf = subdivision.n_fine();
        if mean.len() != nf || step.len() != nf || gain.len() != nf || cascaded_gain.len() != nf || quantised.len() != nf * n {
            return Err(bad("per-vertex arrays of the wrong length"));
        }
        if mean.iter().chain(&gain).chain(&cascaded_gain).any(|x| !x.is_finite()) || step.iter().any(|s| !(s.is_finite() && *s >= 0.0)) {
            return Err(bad("a non-finite value"));
        }
        if controls.n_samples() != n || controls.input_dim() != control_dim {
            return Err(bad("a control regressor of the wrong shape"));
        }
        match (&bones, bone_dim) {
            (None, _) => {}
            (Some(b), Some(d)) if b.n_samples() == n && b.input_dim() == d => {}
            _ => return Err(bad("a cascaded regressor that does not fit the bones")),
        }
        let normals = VertexNormalsOperator::new(subdivision.fine_faces(), nf).map_err(|e| Error::Format(format!("model file: detail normals: {e}")))?;
        let quantised = blocked(&quantised, n);
        Ok(Self { subdivision, normals, n_examples: n, mean, step, gain, cascaded_gain, quantised, controls, bones, shrink, smoothing, stats, scratch: Default::default() })
    }
}

/// The layer as blend shapes (see [`crate::blend_shape_rig`]).
impl DetailLayer {
    /// The Loop operator `fine_from_coarse` of the detailed mesh.
    pub fn subdivision(&self) -> &LoopSubdivision {
        &self.subdivision
    }

    /// The normals operator of the detailed mesh (its fans), the one the synthesis uses.
    pub fn normals_operator(&self) -> &VertexNormalsOperator {
        &self.normals
    }

    /// Area-weighted vertex normals of a detailed mesh (#V_fine), as the synthesis takes them.
    #[track_caller]
    pub fn detailed_normals(&self, fine: &[Vec3]) -> Vec<Vec3> {
        self.normals.compute(fine)
    }

    /// #F, the training examples (one blend-shape weight each).
    pub fn n_examples(&self) -> usize {
        self.n_examples
    }

    /// `mode`'s displacements as a constant plus a linear basis: `mean` (#V_fine) and
    /// `targets` (#F × #V_fine, row-major) with `h_i = mean_i + Σ_f w_f targets_f,i` for the
    /// weights `w` of [`Self::blend_weights`] (the same sum as the synthesis, regrouped:
    /// `targets_f,i = gain_i · step_i · q_i,f`). [`DetailMode::None`]: zeros, no targets.
    pub fn blend_shape_basis(&self, mode: DetailMode) -> (Vec<f64>, Vec<f64>) {
        let nf = self.n_detailed();
        let n = self.n_examples;
        if mode == DetailMode::None {
            return (vec![0.0; nf], Vec::new());
        }
        let gains = self.mode_gains(mode);
        let mean = self.mean.iter().map(|&m| m as f64).collect();
        let mut targets = vec![0.0; n * nf];
        for i in 0..nf {
            let scale = gains.map_or(1.0, |g| g[i] as f64) * self.step[i] as f64;
            for f in 0..n {
                targets[f * nf + i] = scale * self.quantised_at(i, f) as f64;
            }
        }
        (mean, targets)
    }
}

/// The shrinkage `s ∈ [0, 1]` of the regressed deviations that minimises the leave-one-out
/// error of the displacements `h` (#F lists of #V_fine) over all vertices and examples:
/// for each example `j`, the regression fitted on the others predicts
/// `ȳ_{−j} + d_j` at its input, and `s = Σ d·(y_j − ȳ_{−j}) / Σ d²` (clamped).
///
/// Ours, not the paper's: with 8–26 examples, the deviation a held-out pose gets from the
/// regression is partly noise (dynamic folds that the control points do not determine), and
/// shrinking it toward the mean detail trades that noise for bias where it pays, as measured
/// on the training data alone. `s = 1` when it does not pay, or for fewer than 3 examples.
pub fn loo_shrinkage(h: &[Vec<f64>], x: &[f64], kcca: &KccaOptions) -> Result<f64> {
    let n = h.len();
    if n < 3 {
        return Ok(1.0);
    }
    let dx = x.len() / n;
    let nf = h[0].len();
    let mut num = 0.0;
    let mut den = 0.0;
    for j in 0..n {
        let others: Vec<usize> = (0..n).filter(|&l| l != j).collect();
        let xo: Vec<f64> = others.iter().flat_map(|&l| x[l * dx..(l + 1) * dx].iter().copied()).collect();
        let m = ScalarKcca::fit(&xo, n - 1, kcca)?;
        let mut w = vec![0.0; n - 1];
        m.weights_into(&x[j * dx..(j + 1) * dx], &mut w);
        let (a, b) = (0..nf)
            .into_par_iter()
            .with_min_len(1024)
            .map(|i| {
                let y: Vec<f64> = others.iter().map(|&l| h[l][i]).collect();
                let mean = y.iter().sum::<f64>() / y.len() as f64;
                let yc: Vec<f64> = y.iter().map(|v| v - mean).collect();
                let d = m.gain(&yc) * w.iter().zip(&yc).map(|(p, q)| p * q).sum::<f64>();
                (d * (h[j][i] - mean), d * d)
            })
            .reduce(|| (0.0, 0.0), |p, q| (p.0 + q.0, p.1 + q.1));
        num += a;
        den += b;
    }
    Ok(if den > 0.0 { (num / den).clamp(0.0, 1.0) } else { 1.0 })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The unit sphere of the geodesic tests (a Loop-subdivided octahedron, projected).
    fn sphere_base(levels: usize) -> (Vec<Vec3>, Vec<[usize; 3]>) {
        let m = crate::geodesic::tests::sphere(levels);
        (m.vertices().to_vec(), m.faces().to_vec())
    }

    /// The base subdivided and pushed along its normals by `h(i)`: a detailed mesh of the
    /// subdivided topology.
    fn offset(base: &[Vec3], faces: &[[usize; 3]], levels: usize, h: impl Fn(usize, Vec3) -> f64) -> (Vec<Vec3>, Vec<[usize; 3]>) {
        let s = LoopSubdivision::new(faces, base.len(), levels).unwrap();
        let fine = s.apply(base);
        let n = VertexNormalsOperator::new(s.fine_faces(), fine.len()).unwrap().compute(&fine);
        let v = fine.iter().zip(&n).enumerate().map(|(i, (p, nn))| {
            let d = h(i, *p);
            [p[0] + d * nn[0], p[1] + d * nn[1], p[2] + d * nn[2]]
        }).collect();
        (v, s.fine_faces().to_vec())
    }

    #[test]
    fn zero_displacement_reproduces_the_subdivided_base() {
        let (base, faces) = sphere_base(1);
        for levels in 0..=2 {
            let (detail, df) = offset(&base, &faces, levels, |_, _| 0.0);
            let layer = DetailLayer::fit(&[base.clone()], &faces, &[DetailMesh { vertices: &detail, faces: &df }], &[0.0], None, None, &DetailOptions { levels, ..Default::default() }).unwrap();
            let want = LoopSubdivision::new(&faces, base.len(), levels).unwrap().apply(&base);
            for mode in [DetailMode::Predicted, DetailMode::Static, DetailMode::None] {
                let (got, _) = layer.synthesize(&base, mode, &[0.3], None).unwrap();
                assert_eq!(got.len(), want.len());
                // Without displacement, exact; with it, each position comes from the frame's
                // `f32` buffer relative to the box centre: within 2^-25 of the side (2 here).
                let tol = if mode == DetailMode::None { 1e-15 } else { 2f64.powi(-25) * 2.0 * (1.0 + 1e-9) };
                for (a, b) in got.iter().zip(&want) {
                    for k in 0..3 {
                        assert!((a[k] - b[k]).abs() <= tol, "levels {levels} {}: {a:?} vs {b:?}", mode.name());
                    }
                }
            }
            assert_eq!(layer.stats().direct, 1);
        }
    }

    #[test]
    fn one_example_reproduces_its_detail_by_ray_casting() {
        // A detail mesh of another topology (two more levels than the base's one level) that
        // is the offset surface: the ray-cast displacements recover it at the base's vertices.
        let (base, faces) = sphere_base(1);
        let h = |p: Vec3| 0.01 * (6.0 * p[0]).sin() * (4.0 * p[1]).cos();
        let (detail, df) = offset(&base, &faces, 1, |_, p| h(p));
        let (fine_detail, ffaces) = {
            // Subdivide the detail mesh twice more, linearly (midpoints), so its surface is the same.
            let mut v = detail.clone();
            let mut f = df.clone();
            for _ in 0..2 {
                let edges = crate::mesh::edges(&f);
                let n0 = v.len();
                for e in &edges {
                    v.push([(v[e[0]][0] + v[e[1]][0]) / 2.0, (v[e[0]][1] + v[e[1]][1]) / 2.0, (v[e[0]][2] + v[e[1]][2]) / 2.0]);
                }
                let mid = |a: usize, b: usize| n0 + edges.binary_search(&crate::mesh::sorted_edge(a, b)).unwrap();
                f = f.iter().flat_map(|&[a, b, c]| {
                    let (ab, bc, ca) = (mid(a, b), mid(b, c), mid(c, a));
                    [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
                }).collect();
            }
            (v, f)
        };
        let layer = DetailLayer::fit(&[base.clone()], &faces, &[DetailMesh { vertices: &fine_detail, faces: &ffaces }], &[1.0, 2.0], None, None, &DetailOptions::default()).unwrap();
        assert_eq!(layer.stats().direct, 0);
        assert_eq!(layer.stats().fallbacks, 0);
        let (got, _) = layer.synthesize(&base, DetailMode::Predicted, &[5.0, -1.0], None).unwrap();
        for (a, b) in got.iter().zip(&detail) {
            for k in 0..3 {
                assert!((a[k] - b[k]).abs() < 1e-6, "{a:?} vs {b:?}");
            }
        }
    }

    #[test]
    fn training_examples_are_reproduced_and_novel_inputs_interpolate() {
        // Three poses of a sphere whose bump amplitude is a function of a scalar control.
        let (base, faces) = sphere_base(1);
        let amp = [0.0, 0.5, 1.0];
        let bump = |a: f64, p: Vec3| 0.02 * a * (5.0 * p[2]).cos();
        let details: Vec<(Vec<Vec3>, Vec<[usize; 3]>)> = amp.iter().map(|&a| offset(&base, &faces, 1, |_, p| bump(a, p))).collect();
        let meshes: Vec<DetailMesh> = details.iter().map(|(v, f)| DetailMesh { vertices: v, faces: f }).collect();
        let bases = vec![base.clone(); 3];
        let opts = DetailOptions { kcca: KccaOptions { regularization: 1e-9, width_scale: 2.0, ..KccaOptions::default() }, shrinkage: false, ..Default::default() };
        let layer = DetailLayer::fit(&bases, &faces, &meshes, &amp, Some(&amp), None, &opts).unwrap();
        let fine = LoopSubdivision::new(&faces, base.len(), 1).unwrap().apply(&base);
        for (f, &a) in amp.iter().enumerate() {
            for mode in [DetailMode::Predicted, DetailMode::Cascaded] {
                let h = layer.displacements(mode, &[a], Some(&[a])).unwrap();
                for (i, p) in fine.iter().enumerate() {
                    assert!((h[i] - bump(a, *p)).abs() < 1e-6, "{} example {f} vertex {i}: {} vs {}", mode.name(), h[i], bump(a, *p));
                }
            }
        }
        // Static: the reference (first) example's displacements, whatever the input.
        let h = layer.displacements(DetailMode::Static, &[0.9], None).unwrap();
        assert!(h.iter().all(|v| v.abs() < 1e-9));
        // A novel amplitude lands between its neighbours.
        let h = layer.displacements(DetailMode::Predicted, &[0.75], None).unwrap();
        for (i, p) in fine.iter().enumerate() {
            let (lo, hi) = (bump(0.5, *p).min(bump(1.0, *p)), bump(0.5, *p).max(bump(1.0, *p)));
            assert!(h[i] >= lo - 1e-9 && h[i] <= hi + 1e-9, "vertex {i}: {} not in [{lo}, {hi}]", h[i]);
        }
        assert_eq!(layer.bytes_per_vertex(), 22);
    }

    #[test]
    fn fused_synthesis_equals_the_straightforward_path() {
        // The per-frame pass (subdivision into a kept buffer, then per-vertex fan normals and
        // displacement in one pass) against the plain stages: subdivide, scatter every face's
        // cross product to its corners, normalise, displace. Far from the origin, so that a
        // normal that lost translation invariance would show; twice, so the reused buffer is.
        let (base0, faces) = sphere_base(1);
        let base: Vec<Vec3> = base0.iter().map(|q| [q[0] * 2.0 + 300.0, q[1] - 50.0, q[2] * 0.5 + 20.0]).collect();
        let amp = [0.0, 0.5, 1.0];
        let details: Vec<(Vec<Vec3>, Vec<[usize; 3]>)> =
            amp.iter().map(|&a| offset(&base, &faces, 1, |i, _| 0.01 * a * ((i % 7) as f64 - 3.0))).collect();
        let meshes: Vec<DetailMesh> = details.iter().map(|(v, f)| DetailMesh { vertices: v, faces: f }).collect();
        let layer = DetailLayer::fit(&vec![base.clone(); 3], &faces, &meshes, &amp, None, None, &DetailOptions::default()).unwrap();
        let posed: Vec<Vec3> = base.iter().map(|q| [q[0] + 0.1 * q[1].sin(), q[1] * 1.1, q[2] - 0.05 * q[0].cos()]).collect();
        let sub = LoopSubdivision::new(&faces, base.len(), 1).unwrap();
        let fine = sub.apply(&posed);
        let nrm = crate::normals::vertex_normals_of(&fine, sub.fine_faces(), crate::normals::NormalWeighting::Area);
        let (lo, hi) = bounding_box(&fine);
        let side = (0..3).map(|k| hi[k] - lo[k]).fold(0.0, f64::max);
        for x in [0.3, 0.8] {
            let h = layer.displacements(DetailMode::Predicted, &[x], None).unwrap();
            // The chunk's displacements (the vector build where the CPU has one) and the plain ones.
            let w = layer.blend_weights(DetailMode::Predicted, &[x], None).unwrap().unwrap();
            for gains in [Some(&layer.gain[..]), None] {
                let (mut a, mut b) = (vec![0.0; fine.len()], vec![0.0; fine.len()]);
                layer.chunk_displacements(0, &w, gains, &mut a);
                layer.chunk_displacements_portable(0, &w, gains, &mut b);
                let n = layer.n_examples;
                for i in 0..fine.len() {
                    // Without gains: the unit-gain sum over the blocked layout, written out.
                    let want = match gains {
                        Some(_) => h[i],
                        None => {
                            let s: f64 = (0..n).map(|f| layer.quantised[(i / BLOCK) * BLOCK * n + f * BLOCK + i % BLOCK] as f64 * w[f]).sum();
                            (layer.step[i] as f64).mul_add(s, layer.mean[i] as f64)
                        }
                    };
                    // The vector build sums the examples in `f32` (the weights rounded to it):
                    // within (F + 2) · 2^-24 of Σ |q w| steps.
                    let g = gains.map_or(1.0, |g| g[i] as f64);
                    let mass: f64 = (0..n).map(|f| (layer.quantised[(i / BLOCK) * BLOCK * n + f * BLOCK + i % BLOCK] as f64 * w[f]).abs()).sum();
                    let tol = 1e-14 * (1.0 + want.abs()) + (n + 2) as f64 * 2f64.powi(-24) * mass * (g * layer.step[i] as f64).abs();
                    assert!((a[i] - want).abs() <= tol, "vertex {i}: {} vs {want}", a[i]);
                    assert!((b[i] - want).abs() <= 1e-14 * (1.0 + want.abs()), "vertex {i} (plain): {} vs {want}", b[i]);
                }
            }
            // The frame's buffer is `f32` relative to the box centre (300 units away from the
            // coordinates' origin): each position within 2^-25 of the side, each normal's
            // direction within a few 2^-24 · side / (shortest edge) (a difference of two
            // rounded points over the edge), times the displacement; 16 for the fan's shape.
            let shortest = sub.fine_faces().iter().flat_map(|t| (0..3).map(move |k| (t[k], t[(k + 1) % 3]))).map(|(a, b)| (0..3).map(|k| (fine[a][k] - fine[b][k]).powi(2)).sum::<f64>().sqrt()).fold(f64::INFINITY, f64::min);
            let (got, _) = layer.synthesize(&posed, DetailMode::Predicted, &[x], None).unwrap();
            for i in 0..fine.len() {
                let tol = 2f64.powi(-24) * side * (1.0 + 16.0 * h[i].abs() / shortest);
                for k in 0..3 {
                    let want = fine[i][k] + h[i] * nrm[i][k];
                    assert!((got[i][k] - want).abs() <= tol, "vertex {i}: {:?} vs {want}", got[i]);
                }
            }
        }
    }

    #[test]
    fn bad_input_is_an_error() {
        let (base, faces) = sphere_base(0);
        let (d, df) = offset(&base, &faces, 1, |_, _| 0.0);
        let mesh = DetailMesh { vertices: &d, faces: &df };
        let fit = |opts: &DetailOptions, targets: &[DetailMesh], x: &[f64]| DetailLayer::fit(&[base.clone()], &faces, targets, x, None, None, opts);
        assert!(fit(&DetailOptions { levels: 3, ..Default::default() }, &[mesh], &[0.0]).is_err());
        assert!(fit(&DetailOptions { max_ray_distance: -1.0, ..Default::default() }, &[mesh], &[0.0]).is_err());
        assert!(matches!(fit(&DetailOptions::default(), &[mesh, mesh], &[0.0]), Err(Error::ShapeMismatch { .. })));
        let mut nan = d.clone();
        nan[3][1] = f64::NAN;
        let e = fit(&DetailOptions::default(), &[DetailMesh { vertices: &nan, faces: &df }], &[0.0]).unwrap_err();
        assert!(e.to_string().contains("detail mesh 0"), "{e}");
        let layer = fit(&DetailOptions::default(), &[mesh], &[0.0]).unwrap();
        assert!(matches!(layer.synthesize(&base[..3], DetailMode::Predicted, &[0.0], None), Err(Error::ShapeMismatch { .. })));
        assert!(matches!(layer.synthesize(&base, DetailMode::Predicted, &[0.0, 1.0], None), Err(Error::ShapeMismatch { .. })));
        assert!(layer.synthesize(&base, DetailMode::Cascaded, &[0.0], None).unwrap_err().to_string().contains("bone"));
        assert!(DetailMode::parse("wrinkly").unwrap_err().to_string().contains("predicted"));
    }
    #[test]
    fn shrinkage_follows_predictability() {
        let mut seed = 5u64;
        let mut rnd = || {
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((seed >> 11) as f64) / ((1u64 << 53) as f64) * 2.0 - 1.0
        };
        let n = 12;
        let x: Vec<f64> = (0..2 * n).map(|_| rnd()).collect();
        // Displacements that are a smooth function of the input: little to shrink.
        let smooth: Vec<Vec<f64>> = (0..n).map(|j| (0..200).map(|i| (x[2 * j] * (1.0 + i as f64 * 0.01)).sin() + 0.3 * x[2 * j + 1]).collect()).collect();
        // Displacements unrelated to the input: the regression only adds noise.
        let noise: Vec<Vec<f64>> = (0..n).map(|_| (0..200).map(|_| rnd()).collect()).collect();
        let opts = KccaOptions { width_scale: 2.0, ..KccaOptions::default() };
        let (a, b) = (loo_shrinkage(&smooth, &x, &opts).unwrap(), loo_shrinkage(&noise, &x, &opts).unwrap());
        assert!(a > 0.8, "predictable: {a}");
        assert!(b < 0.2, "noise: {b}");
        assert_eq!(loo_shrinkage(&noise[..2], &x[..4], &opts).unwrap(), 1.0);
    }
}
