//! The trained deformation model: training (§6.1) and synthesis (§7, Eq. 1–3).
//!
//! Large scale: abstract bones and skinning weights fitted over all examples; each bone's
//! rotation predicted from control points by kernel CCA, local in geometry space (§6.1.1:
//! its `kc` geodesically nearest control points) and in pose space (§6.1.2: one model per
//! example pose over its `kp` nearest poses, blended by the heat kernel of Eq. 2–3); bone
//! translations from the precomputed Poisson solve (§6.1.3); linear blend skinning (Eq. 1).
//! The ablations of Fig. 6 and two plain baselines share the same interface.

use crate::abstract_bones::{abstract_bones, AbstractBones, BoneOptions};
use crate::blend_shape_rig::BlendShapeRig;
use crate::detail_layer::{DetailLayer, DetailMesh, DetailMode, DetailOptions, DetailSource, DetailTimes};
use crate::taubin_smoothing::taubin_smoothing;
use crate::edge_stretch::EdgeStretch;
use crate::kcca::{KccaOptions, KccaRegressor};
use crate::local_controls::{bone_centre_vertices, edge_path_distances, geometry_local_controls};
use crate::model_format::{Reader, Writer};
use crate::poisson_translation::PoissonTranslation;
use crate::quaternion::{blend, from_vec4, hemisphere_aligned, relative_rotation, to_vec4};
use crate::rbf::{RbfOptions, RbfRegressor};
use crate::ridge::{RidgeOptions, RidgeRegressor};
use crate::rig_frame::{DetailWeights, RigFrame};
use crate::rigid_alignment::RigidTransform;
use crate::skinning_weights::{lbs_errors, refit_bone_transforms, skinning_weights, LbsOperator, SkinningOptions, SkinningWeights};
use crate::regressor::Regressor;
use crate::{Error, Result, TriMesh, Vec3};
use nalgebra::{Matrix3, Quaternion, Rotation3, UnitQuaternion, Vector3};
use rayon::prelude::*;
use std::time::Instant;

/// How bone rotations (or, for the baselines, vertex positions) are predicted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Method {
    /// The paper: local in geometry space and in pose space (Fig. 6d).
    Local,
    /// Feng et al. 2008: one model per bone from all control points and all examples (Fig. 6a).
    Global,
    /// Local in geometry space only (Fig. 6b).
    GeometryLocal,
    /// Local in pose space only (Fig. 6c).
    PoseLocal,
    /// Ours: `Local` with stretch-aware edges in the translation solve
    /// ([`crate::edge_stretch`]), so skin that stretches no longer makes the bones drift.
    LocalStretch,
    /// Ours: `GeometryLocal` with stretch-aware edges.
    GeometryStretch,
    /// Ablation: `Global` with stretch-aware edges, what the stretch fix alone gives
    /// (isolates what geometry locality adds once the bones no longer drift).
    GlobalStretch,
    /// Baseline: linear ridge regression from the control vector to vertex positions.
    Ridge,
    /// Baseline: Gaussian RBF pose-space interpolation of vertex positions.
    Rbf,
}

impl Method {
    pub const ALL: [Method; 9] = [Method::GeometryStretch, Method::LocalStretch, Method::GlobalStretch, Method::Local, Method::Global, Method::GeometryLocal, Method::PoseLocal, Method::Ridge, Method::Rbf];

    pub fn name(self) -> &'static str {
        match self {
            Method::Local => "local",
            Method::Global => "global",
            Method::GeometryLocal => "geometry-local",
            Method::PoseLocal => "pose-local",
            Method::LocalStretch => "local-stretch",
            Method::GeometryStretch => "geometry-stretch",
            Method::GlobalStretch => "global-stretch",
            Method::Ridge => "ridge",
            Method::Rbf => "rbf",
        }
    }

    pub fn parse(s: &str) -> Result<Self> {
        Method::ALL.into_iter().find(|m| m.name() == s).ok_or_else(|| {
            let names: Vec<&str> = Method::ALL.iter().map(|m| m.name()).collect();
            Error::InvalidInput(format!("unknown method {s:?}; choose one of {}", names.join(", ")))
        })
    }

    fn uses_bones(self) -> bool {
        !matches!(self, Method::Ridge | Method::Rbf)
    }

    fn geometry_local(self) -> bool {
        matches!(self, Method::Local | Method::GeometryLocal | Method::LocalStretch | Method::GeometryStretch)
    }

    fn pose_local(self) -> bool {
        matches!(self, Method::Local | Method::PoseLocal | Method::LocalStretch)
    }

    fn stretch(self) -> bool {
        matches!(self, Method::LocalStretch | Method::GeometryStretch | Method::GlobalStretch)
    }
}

/// Training options. The defaults are the paper's (`kc = kp = 7`, `β = 3`, 4 influences)
/// except the method (ours, [`Method::GeometryStretch`]) and the kernel width (2×).
#[derive(Debug, Clone)]
pub struct ModelOptions {
    pub method: Method,
    /// Abstract bone count; `None`: [`crate::abstract_bones::default_bone_count`].
    pub n_bones: Option<usize>,
    /// Control points per bone in geometry space (§6.1.1), default 7.
    pub kc: usize,
    /// Neighbouring poses per local model (§6.1.2), default 7.
    pub kp: usize,
    /// Weight of the control-point term of the Poisson solve (§6.1.3), default 3.
    pub beta: f64,
    /// Skinning influences per vertex, 1..=8, default 4.
    pub max_influences: usize,
    /// Alternations of bone-transform refits and weight refits after the first fit, default 1.
    pub refits: usize,
    /// Heat-kernel width of Eq. (2) as a multiple of the mean nearest-example distance, default 1.
    pub sigma_scale: f64,
    /// `γ`: weight of a prior towards regressed bone translations in the Poisson solve
    /// (ours, not the paper's; 0 is the paper's solve). See [`PoissonTranslation::solve`].
    pub translation_prior: f64,
    /// Kernel CCA options of every bone model.
    pub kcca: KccaOptions,
}

/// The most abstract bones a model may have: the translation solve assembles its normal
/// matrix densely (#B²) before sparsifying it.
pub const MAX_BONES: usize = 5000;

impl ModelOptions {
    /// Errors for any option out of range, before any work is done.
    pub fn validate(&self) -> Result<()> {
        let positive = |what: &str, x: f64| {
            if x > 0.0 && x.is_finite() { Ok(()) } else { Err(Error::InvalidInput(format!("{what} must be positive and finite, got {x}"))) }
        };
        if self.kc == 0 || self.kp == 0 {
            return Err(Error::InvalidInput(format!("kc and kp must be at least 1, got kc={} kp={}", self.kc, self.kp)));
        }
        if !(1..=crate::skinning_weights::MAX_INFLUENCES).contains(&self.max_influences) {
            return Err(Error::InvalidInput(format!("max_influences must be in 1..=8, got {}", self.max_influences)));
        }
        if let Some(b) = self.n_bones {
            if b == 0 || b > MAX_BONES {
                return Err(Error::InvalidInput(format!("the bone count must be in 1..={MAX_BONES}, got {b}")));
            }
        }
        positive("the control weight β", self.beta)?;
        positive("sigma_scale", self.sigma_scale)?;
        positive("the KCCA kernel width", self.kcca.width_scale)?;
        if !(self.translation_prior >= 0.0 && self.translation_prior.is_finite()) {
            return Err(Error::InvalidInput(format!("translation_prior must be finite and non-negative, got {}", self.translation_prior)));
        }
        if !(self.kcca.regularization >= 0.0 && self.kcca.regularization.is_finite()) {
            return Err(Error::InvalidInput(format!("the KCCA regularisation must be finite and non-negative, got {}", self.kcca.regularization)));
        }
        Ok(())
    }
}

impl Default for ModelOptions {
    fn default() -> Self {
        Self {
            method: Method::GeometryStretch,
            n_bones: None,
            kc: 7,
            kp: 7,
            beta: 3.0,
            max_influences: 4,
            refits: 1,
            sigma_scale: 1.0,
            translation_prior: 0.0,
            // σ = 2 × the mean pairwise input distance: smoother, closer to linear
            // extrapolation than 1×, and better on every data set we measured.
            kcca: KccaOptions { width_scale: 2.0, ..KccaOptions::default() },
        }
    }
}

/// Per-frame synthesis time of each stage, in seconds.
#[derive(Debug, Clone, Copy, Default)]
pub struct StageTimes {
    pub rotations: f64,
    pub translations: f64,
    pub skinning: f64,
}

/// A trained model: the rest mesh, the control layout and the predictor.
pub struct Model {
    method: Method,
    /// The rest (reference) pose, #V, and its triangles, #T.
    rest: Vec<Vec3>,
    faces: Vec<[usize; 3]>,
    /// Control vertices, #K distinct indices into `rest`.
    controls: Vec<usize>,
    kc: usize,
    kp: usize,
    beta: f64,
    max_influences: usize,
    sigma_scale: f64,
    translation_prior: f64,
    n_examples: usize,
    predictor: Predictor,
    /// The fine-scale layer (§6.2), if trained with details.
    details: Option<DetailLayer>,
}

// One predictor per model, so the size difference of the variants costs nothing.
#[allow(clippy::large_enum_variant)]
enum Predictor {
    Bones(BoneRig),
    /// Baselines: a regressor from the control vector (3K) to blend coefficients of the
    /// training poses (F); vertex positions are those coefficients times the examples.
    /// Both regressors are linear in their training outputs, so regressing the identity
    /// matrix and blending the examples equals regressing the vertices, at F×3V storage
    /// instead of 3K×3V.
    Vertex { regressor: VertexRegressor, examples: Vec<Vec3> },
}

enum VertexRegressor {
    Ridge(RidgeRegressor),
    Rbf(RbfRegressor),
}

impl VertexRegressor {
    fn get(&self) -> &dyn Regressor {
        match self {
            VertexRegressor::Ridge(r) => r,
            VertexRegressor::Rbf(r) => r,
        }
    }
}

struct BoneRig {
    /// Bone of each triangle, #T (for display: the paper's Fig. 4a).
    face_bone: Vec<usize>,
    weights: SkinningWeights,
    /// `weights` compact, for the per-frame skinning; rebuilt when loaded.
    lbs: LbsOperator,
    bones: Vec<BoneModel>,
    /// LBS fitting error of each training example (Table 2 measure), #F.
    lbs_errors: Vec<f64>,
    /// Rebuilt from `rest`, the edges, `weights`, `controls` and `beta` when loaded.
    poisson: PoissonTranslation,
    /// Stretch-aware edge targets (the `*-stretch` methods only).
    stretch: Option<EdgeStretch>,
    /// Bones sharing one control set also share their neighbouring poses and the kernel
    /// step of every local model; derived from `bones` (see [`kernel_groups`]).
    groups: Vec<Vec<usize>>,
    /// Every bone's model heads in one array; derived from `bones`.
    heads: BoneHeads,
}

/// The linear heads ([`KccaRegressor::append_head`]) of every bone's models in one
/// contiguous array, group by group of [`kernel_groups`] (the order a frame visits them) and,
/// within a bone, model by model (the rotation's, then the translation's): a frame then reads
/// about 1 KB a bone as one stream, not half a dozen small allocations a model and the bone
/// itself (the rotation stage was bound by those misses). The models keep their own copies
/// (the model file, training).
#[derive(Debug, Clone, Default)]
struct BoneHeads {
    /// Bone `j`'s model `l` is entry `first[j] + l` (#B + 1, in bone order).
    first: Vec<usize>,
    /// Per group: its leader's first model's kernel head
    /// ([`KccaRegressor::append_kernel_head`]), `data[start..end]`, just before the group's
    /// heads (the global methods' one kernel step a group; empty for the pose-local ones).
    kernels: Vec<(usize, usize)>,
    entries: Vec<HeadEntry>,
    data: Vec<f64>,
}

#[derive(Debug, Clone, Copy, Default)]
struct HeadEntry {
    /// The rotation model's head, `data[start..end]`.
    rotation: (usize, usize),
    translation: TranslationHead,
}

/// A bone's translation model (with a translation prior), for one of its poses.
#[derive(Debug, Clone, Copy, Default)]
enum TranslationHead {
    /// None: the model has no translation prior.
    #[default]
    Absent,
    /// Its head, `data[start..end]`; it has the centres and width of the rotation model
    /// beside it (as trained: both fit the same inputs), so one kernel vector serves both.
    Shared(usize, usize),
    /// A kernel of its own (a file that breaks the above: slower, never wrong).
    Own,
}

impl BoneHeads {
    /// `pose_local`: the method's models are per pose (no group-wide kernel head kept).
    fn new(bones: &[BoneModel], groups: &[Vec<usize>], pose_local: bool) -> Self {
        let mut first = Vec::with_capacity(bones.len() + 1);
        first.push(0);
        for b in bones {
            first.push(first.last().copied().unwrap_or(0) + b.models.len());
        }
        let mut h = BoneHeads { entries: vec![HeadEntry::default(); *first.last().unwrap_or(&0)], first, ..Default::default() };
        for members in groups {
            if !pose_local {
                let k = h.data.len();
                bones[members[0]].models[0].append_kernel_head(&mut h.data);
                h.kernels.push((k, h.data.len()));
            }
            for &j in members {
                let b = &bones[j];
                let shared = b.t_models.len() == b.models.len() && b.t_models.iter().zip(&b.models).all(|(t, m)| t.shares_kernel_with(m));
                for (l, m) in b.models.iter().enumerate() {
                    let r = h.data.len();
                    m.append_head(&mut h.data);
                    let rotation = (r, h.data.len());
                    let translation = if b.t_models.is_empty() {
                        TranslationHead::Absent
                    } else if shared {
                        let t = h.data.len();
                        b.t_models[l].append_head(&mut h.data);
                        TranslationHead::Shared(t, h.data.len())
                    } else {
                        TranslationHead::Own
                    };
                    h.entries[h.first[j] + l] = HeadEntry { rotation, translation };
                }
            }
        }
        h
    }

    /// Bone `j`'s model `l`: its rotation head, and its translation's.
    #[inline]
    fn get(&self, j: usize, l: usize) -> (&[f64], TranslationHead) {
        let e = self.entries[self.first[j] + l];
        (&self.data[e.rotation.0..e.rotation.1], e.translation)
    }

    #[inline]
    fn slice(&self, start: usize, end: usize) -> &[f64] {
        &self.data[start..end]
    }
}

/// Everything one bone needs at synthesis time.
struct BoneModel {
    /// Control slots (indices into `Model::controls`) of this bone's input vector.
    inputs: Vec<usize>,
    /// Each example's input vector, #F × 3|inputs| row-major.
    example_x: Vec<f64>,
    /// The bone's `example_from_rest` rotation in each example, #F, `w ≥ 0`.
    example_q: Vec<UnitQuaternion<f64>>,
    /// `σ` of Eq. (2).
    sigma: f64,
    /// Pose-local: one model per example `i`, predicting `q_i⁻¹·q` (#F models).
    /// Otherwise one model over all examples predicting `q` itself.
    models: Vec<KccaRegressor>,
    /// The bone's `example_from_rest` translation in each example, #F.
    example_t: Vec<Vector3<f64>>,
    /// With a translation prior: like `models`, predicting `R_iᵀ(t − t_i)` (or `t`); else empty.
    t_models: Vec<KccaRegressor>,
}

impl Model {
    /// Trains a model on `examples` (#F lists of #V positions, rigidly aligned to the
    /// rest pose `examples[reference]`), triangles `faces` and `controls` (#K vertex indices).
    pub fn fit(examples: &[Vec<Vec3>], faces: &[[usize; 3]], controls: &[usize], reference: usize, options: &ModelOptions) -> Result<Model> {
        if examples.is_empty() {
            return Err(Error::InvalidInput("training needs at least one example".into()));
        }
        if reference >= examples.len() {
            return Err(Error::IndexOutOfRange { what: "reference example", index: reference, len: examples.len() });
        }
        let mesh = TriMesh::new(examples[reference].clone(), faces.to_vec())?;
        let nv = mesh.n_vertices();
        for (f, ex) in examples.iter().enumerate() {
            if ex.len() != nv {
                return Err(Error::InvalidInput(format!("example {f} has {} vertices, the reference has {nv}", ex.len())));
            }
            if let Some(v) = ex.iter().position(|q| q.iter().any(|x| !x.is_finite())) {
                return Err(Error::InvalidInput(format!("example {f} has a non-finite coordinate at vertex {v}")));
            }
        }
        validate_controls(controls, nv)?;
        crate::connected_pieces::require_controlled_pieces(faces, nv, controls)?;
        options.validate()?;
        // Put the reference first: it is the rest pose of every bone.
        let mut ordered: Vec<Vec<Vec3>> = Vec::with_capacity(examples.len());
        ordered.push(examples[reference].clone());
        ordered.extend(examples.iter().enumerate().filter(|(i, _)| *i != reference).map(|(_, e)| e.clone()));
        let inputs_all: Vec<f64> = ordered.iter().flat_map(|ex| controls.iter().flat_map(move |&c| ex[c])).collect();
        let n = ordered.len();

        let predictor = if options.method.uses_bones() {
            Predictor::Bones(BoneRig::fit(&mesh, &ordered, controls, options)?)
        } else {
            let identity: Vec<f64> = (0..n * n).map(|k| if k / n == k % n { 1.0 } else { 0.0 }).collect();
            let regressor = match options.method {
                Method::Ridge => VertexRegressor::Ridge(RidgeRegressor::fit(&inputs_all, &identity, n, RidgeOptions::default())?),
                _ => VertexRegressor::Rbf(RbfRegressor::fit(&inputs_all, &identity, n, RbfOptions::default())?),
            };
            Predictor::Vertex { regressor, examples: ordered.concat() }
        };
        Ok(Model {
            method: options.method,
            rest: mesh.vertices().to_vec(),
            faces: faces.to_vec(),
            controls: controls.to_vec(),
            kc: options.kc,
            kp: options.kp,
            beta: options.beta,
            max_influences: options.max_influences,
            sigma_scale: options.sigma_scale,
            translation_prior: options.translation_prior,
            n_examples: n,
            predictor,
            details: None,
        })
    }

    pub fn method(&self) -> Method {
        self.method
    }

    /// The rest pose, #V.
    pub fn rest(&self) -> &[Vec3] {
        &self.rest
    }

    pub fn faces(&self) -> &[[usize; 3]] {
        &self.faces
    }

    /// Control vertex indices, #K.
    pub fn controls(&self) -> &[usize] {
        &self.controls
    }

    pub fn n_examples(&self) -> usize {
        self.n_examples
    }

    pub fn beta(&self) -> f64 {
        self.beta
    }

    /// (kc, kp, max_influences, sigma_scale) as trained.
    pub fn local_options(&self) -> (usize, usize, usize, f64) {
        (self.kc, self.kp, self.max_influences, self.sigma_scale)
    }

    /// `γ`, the translation prior weight (0: the paper's solve).
    pub fn translation_prior(&self) -> f64 {
        self.translation_prior
    }

    /// #B, or 0 for the vertex baselines.
    pub fn n_bones(&self) -> usize {
        match &self.predictor {
            Predictor::Bones(r) => r.bones.len(),
            Predictor::Vertex { .. } => 0,
        }
    }

    /// Bone of each triangle (#T), for the bone methods.
    pub fn face_bone(&self) -> Option<&[usize]> {
        match &self.predictor {
            Predictor::Bones(r) => Some(&r.face_bone),
            Predictor::Vertex { .. } => None,
        }
    }

    /// Skinning weights, for the bone methods.
    pub fn weights(&self) -> Option<&SkinningWeights> {
        match &self.predictor {
            Predictor::Bones(r) => Some(&r.weights),
            Predictor::Vertex { .. } => None,
        }
    }

    /// LBS fitting error of each training example (reference first), for the bone methods.
    pub fn lbs_errors(&self) -> Option<&[f64]> {
        match &self.predictor {
            Predictor::Bones(r) => Some(&r.lbs_errors),
            Predictor::Vertex { .. } => None,
        }
    }

    /// Each bone's input control slots (geometry-local sets), for the bone methods.
    pub fn bone_inputs(&self) -> Option<Vec<&[usize]>> {
        match &self.predictor {
            Predictor::Bones(r) => Some(r.bones.iter().map(|b| b.inputs.as_slice()).collect()),
            Predictor::Vertex { .. } => None,
        }
    }

    /// Synthesises the mesh (#V) for control positions `c` (#K).
    pub fn synthesize(&self, c: &[Vec3]) -> Result<Vec<Vec3>> {
        self.synthesize_timed(c).map(|(v, _)| v)
    }

    /// [`Self::synthesize`] with the time of each stage.
    pub fn synthesize_timed(&self, c: &[Vec3]) -> Result<(Vec<Vec3>, StageTimes)> {
        let (v, t, _) = self.synthesize_base(c, false)?;
        Ok((finite_synthesis(v, "vertex")?, t))
    }

    /// [`Self::synthesize_timed`] into the caller's array `out` (#V).
    pub fn synthesize_into(&self, c: &[Vec3], out: &mut [Vec3]) -> Result<StageTimes> {
        if out.len() != self.rest.len() {
            return Err(Error::ShapeMismatch { what: "output vertex count", expected: self.rest.len(), got: out.len() });
        }
        let times = match &self.predictor {
            Predictor::Bones(rig) => {
                self.check_controls(c)?;
                let (frame, mut times) = self.rig_frame_timed(c, None)?;
                let t2 = Instant::now();
                rig.lbs.apply_into(&self.rest, &frame.pose_from_rest, out);
                times.skinning = t2.elapsed().as_secs_f64();
                times
            }
            Predictor::Vertex { .. } => {
                let (v, t, _) = self.synthesize_base(c, false)?;
                out.copy_from_slice(&v);
                t
            }
        };
        check_finite(out, "vertex")?;
        Ok(times)
    }

    /// Errors unless `c` is #K finite control positions.
    fn check_controls(&self, c: &[Vec3]) -> Result<()> {
        if c.len() != self.controls.len() {
            return Err(Error::ShapeMismatch { what: "control point count", expected: self.controls.len(), got: c.len() });
        }
        if let Some(index) = c.iter().position(|q| q.iter().any(|x| !x.is_finite())) {
            return Err(Error::NonFinite { what: "control point", index });
        }
        Ok(())
    }

    /// The rig state for control positions `c` (#K): every bone's `pose_from_rest`
    /// transform (predicted rotations, Eq. 2–3, and the Poisson translations, §6.1.3) and,
    /// with `detail` (not [`DetailMode::None`]), that mode's blend-shape weights. Errors for
    /// the vertex baselines (no bones), or a detail mode the model cannot give.
    pub fn rig_frame(&self, c: &[Vec3], detail: Option<DetailMode>) -> Result<RigFrame> {
        self.check_controls(c)?;
        let (frame, _) = self.rig_frame_timed(c, detail)?;
        let transforms_finite = frame.pose_from_rest.iter().all(|t| t.rotation.iter().chain(t.translation.iter()).all(|x| x.is_finite()));
        let weights_finite = frame.detail.as_ref().is_none_or(|d| d.weights.iter().all(|x| x.is_finite()));
        if !(transforms_finite && weights_finite) {
            // As `finite_synthesis`: no NaN leaves the library, for the exporters either.
            return Err(Error::Numerical("the rig frame is not finite: the model's values overflow for this pose (a damaged or hand-made model file?)".into()));
        }
        Ok(frame)
    }

    /// [`Self::rig_frame`] (controls already checked) with the rotation and translation times.
    fn rig_frame_timed(&self, c: &[Vec3], detail: Option<DetailMode>) -> Result<(RigFrame, StageTimes)> {
        let rig = self.bone_rig()?;
        let layer = match detail {
            None | Some(DetailMode::None) => None,
            Some(mode) => Some((mode, self.details.as_ref().ok_or_else(|| Error::InvalidInput("this model has no detail layer (train it with details)".into()))?)),
        };
        let mut times = StageTimes::default();
        let t0 = Instant::now();
        let (rotations, prior) = rig.predict(c, self.kp, self.method.pose_local());
        let t1 = Instant::now();
        let translations = match &rig.stretch {
            Some(s) => rig.poisson.solve_stretched(&rotations, c, prior.as_deref(), s, &c.iter().flatten().copied().collect::<Vec<_>>())?,
            None => rig.poisson.solve(&rotations, c, prior.as_deref(), None)?,
        };
        let t2 = Instant::now();
        let pose_from_rest: Vec<RigidTransform> = rotations
            .iter()
            .zip(&translations)
            .map(|(r, t)| RigidTransform { rotation: *r, translation: *t, scale: 1.0 })
            .collect();
        times.rotations = (t1 - t0).as_secs_f64();
        times.translations = (t2 - t1).as_secs_f64();
        let detail = match layer {
            None => None,
            Some((mode, layer)) => {
                let x: Vec<f64> = c.iter().flatten().copied().collect();
                // The bone features (and the rest mesh's size they are scaled by: a pass over
                // every rest vertex) only for the mode that reads them.
                let bone_x: Option<Vec<f64>> = (mode == DetailMode::Cascaded).then(|| {
                    let length = self.rest_length();
                    pose_from_rest.iter().flat_map(|t| bone_feature(&t.rotation, &t.translation, length)).collect()
                });
                layer.blend_weights(mode, &x, bone_x.as_deref())?.map(|weights| DetailWeights { mode, weights })
            }
        };
        Ok((RigFrame { pose_from_rest, detail }, times))
    }

    /// The bone rig, or an error naming the method for the vertex baselines.
    fn bone_rig(&self) -> Result<&BoneRig> {
        match &self.predictor {
            Predictor::Bones(rig) => Ok(rig),
            Predictor::Vertex { .. } => Err(Error::InvalidInput(format!(
                "the {} method has no bones, so it has no skinned rig (its frames are blends of the training meshes; export them baked as a point cache)",
                self.method.name()
            ))),
        }
    }

    /// The per-frame skinning operator (the bone methods; None for the vertex baselines):
    /// what a client that applies [`RigFrame`]s itself (the viewer's GPU path) skins with.
    pub fn lbs_operator(&self) -> Option<&LbsOperator> {
        match &self.predictor {
            Predictor::Bones(rig) => Some(&rig.lbs),
            Predictor::Vertex { .. } => None,
        }
    }

    /// Eq. (1) for a frame: the rest pose (#V) skinned by `frame`'s bones.
    pub fn skin(&self, frame: &RigFrame) -> Result<Vec<Vec3>> {
        let rig = self.bone_rig()?;
        if frame.pose_from_rest.len() != rig.weights.n_bones {
            return Err(Error::ShapeMismatch { what: "rig frame bone count", expected: rig.weights.n_bones, got: frame.pose_from_rest.len() });
        }
        Ok(rig.lbs.apply(&self.rest, &frame.pose_from_rest))
    }

    /// A frame applied with its detail: the base ([`Self::skin`], #V) and the detailed mesh
    /// (#V_fine: subdivided, normals, displaced by the frame's weights, Eq. 4; no weights:
    /// the subdivided base). Errors without a detail layer.
    pub fn apply_rig_frame_detailed(&self, frame: &RigFrame) -> Result<(Vec<Vec3>, Vec<Vec3>)> {
        let layer = self.details.as_ref().ok_or_else(|| Error::InvalidInput("this model has no detail layer (train it with details)".into()))?;
        let base = self.skin(frame)?;
        let (mode, weights) = match &frame.detail {
            Some(d) => (d.mode, Some(d.weights.as_slice())),
            None => (DetailMode::None, None),
        };
        let (detailed, _) = layer.synthesize_weighted(&base, mode, weights)?;
        Ok((base, detailed))
    }

    /// The large-scale synthesis; with `want_transforms`, also every bone's predicted
    /// `pose_from_rest` transform (bone methods; the cascaded detail mode's input).
    /// Bone methods: [`Self::rig_frame`] skinned ([`Self::skin`]).
    fn synthesize_base(&self, c: &[Vec3], want_transforms: bool) -> Result<(Vec<Vec3>, StageTimes, Option<Vec<RigidTransform>>)> {
        self.check_controls(c)?;
        let mut times = StageTimes::default();
        match &self.predictor {
            Predictor::Bones(rig) => {
                let (frame, mut times) = self.rig_frame_timed(c, None)?;
                let t2 = Instant::now();
                let v = rig.lbs.apply(&self.rest, &frame.pose_from_rest);
                times.skinning = t2.elapsed().as_secs_f64();
                Ok((v, times, want_transforms.then_some(frame.pose_from_rest)))
            }
            Predictor::Vertex { regressor, examples } => {
                let t0 = Instant::now();
                let x: Vec<f64> = c.iter().flatten().copied().collect();
                let coef = regressor.get().predict(&x);
                times.rotations = t0.elapsed().as_secs_f64();
                let t1 = Instant::now();
                let nv = self.rest.len();
                let v = (0..nv)
                    .into_par_iter()
                    .with_min_len(2048)
                    .map(|i| {
                        let mut q = [0.0; 3];
                        for (f, &a) in coef.iter().enumerate() {
                            let e = examples[f * nv + i];
                            for k in 0..3 {
                                q[k] += a * e[k];
                            }
                        }
                        q
                    })
                    .collect();
                times.skinning = t1.elapsed().as_secs_f64();
                Ok((v, times, None))
            }
        }
    }

    /// The model as bytes of the versioned model format ([`crate::model_format`]).
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut w = Writer::new();
        w.str(b"METH", self.method.name());
        w.f64s(b"REST", &self.rest.concat());
        w.usizes(b"FACE", &self.faces.concat());
        w.usizes(b"CTRL", &self.controls);
        w.u64(b"KC  ", self.kc as u64);
        w.u64(b"KP  ", self.kp as u64);
        w.f64(b"BETA", self.beta);
        w.u64(b"MAXI", self.max_influences as u64);
        w.f64(b"SIGS", self.sigma_scale);
        w.f64(b"TPRI", self.translation_prior);
        w.u64(b"NEXM", self.n_examples as u64);
        match &self.predictor {
            Predictor::Bones(rig) => {
                w.usizes(b"FBON", &rig.face_bone);
                w.u64(b"NBON", rig.bones.len() as u64);
                let counts: Vec<usize> = rig.weights.influences.iter().map(|i| i.len()).collect();
                w.usizes(b"WCNT", &counts);
                w.usizes(b"WBON", &rig.weights.influences.iter().flatten().map(|e| e.0).collect::<Vec<_>>());
                w.f64s(b"WVAL", &rig.weights.influences.iter().flatten().map(|e| e.1).collect::<Vec<_>>());
                w.f64s(b"LBSE", &rig.lbs_errors);
                for b in &rig.bones {
                    w.usizes(b"BINP", &b.inputs);
                    w.f64s(b"BEXX", &b.example_x);
                    w.f64s(b"BEXQ", &b.example_q.iter().flat_map(to_vec4).collect::<Vec<_>>());
                    w.f64(b"BSIG", b.sigma);
                    w.u64(b"BNMO", b.models.len() as u64);
                    for m in &b.models {
                        m.write(&mut w);
                    }
                    w.f64s(b"BEXT", &b.example_t.iter().flat_map(|t| t.data.0[0]).collect::<Vec<_>>());
                    w.u64(b"BNTM", b.t_models.len() as u64);
                    for m in &b.t_models {
                        m.write(&mut w);
                    }
                }
                if let Some(st) = &rig.stretch {
                    st.write(&mut w);
                }
            }
            Predictor::Vertex { regressor, examples } => {
                match regressor {
                    VertexRegressor::Ridge(r) => r.write(&mut w),
                    VertexRegressor::Rbf(r) => r.write(&mut w),
                }
                w.f64s(b"VEXM", &examples.concat());
            }
        }
        if let Some(d) = &self.details {
            d.write(&mut w);
        }
        w.finish()
    }

    /// Reads a model written by [`Self::to_bytes`]; every shape and index is checked.
    pub fn from_bytes(bytes: &[u8]) -> Result<Model> {
        let bad = |what: &str| Error::Format(format!("model file is inconsistent: {what}"));
        let mut r = Reader::new(bytes)?;
        let method = Method::parse(&r.str(b"METH")?).map_err(|e| Error::Format(format!("model file: {e}")))?;
        let rest = triples(r.f64s(b"REST")?).ok_or_else(|| bad("rest vertices"))?;
        let faces_flat = r.usizes(b"FACE")?;
        if faces_flat.len() % 3 != 0 {
            return Err(bad("faces"));
        }
        let faces: Vec<[usize; 3]> = faces_flat.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
        let mesh = TriMesh::new(rest.clone(), faces.clone()).map_err(|e| Error::Format(format!("model file: rest mesh: {e}")))?;
        let controls = r.usizes(b"CTRL")?;
        validate_controls(&controls, rest.len()).map_err(|e| Error::Format(format!("model file: {e}")))?;
        let kc = r.usize(b"KC  ")?;
        let kp = r.usize(b"KP  ")?;
        let beta = r.f64(b"BETA")?;
        let max_influences = r.usize(b"MAXI")?;
        let sigma_scale = r.f64(b"SIGS")?;
        let translation_prior = r.f64(b"TPRI")?;
        let stored = ModelOptions {
            method,
            n_bones: None,
            kc,
            kp,
            beta,
            max_influences,
            refits: 0,
            sigma_scale,
            translation_prior,
            kcca: KccaOptions::default(),
        };
        stored.validate().map_err(|e| Error::Format(format!("model file: {e}")))?;
        let n_examples = r.usize(b"NEXM")?;
        if n_examples == 0 {
            return Err(bad("no training examples"));
        }
        let nv = rest.len();
        let predictor = if method.uses_bones() {
            let face_bone = r.usizes(b"FBON")?;
            let nb = r.usize(b"NBON")?;
            if face_bone.len() != faces.len() || face_bone.iter().any(|&b| b >= nb) {
                return Err(bad("bone of each triangle"));
            }
            let counts = r.usizes(b"WCNT")?;
            let wb = r.usizes(b"WBON")?;
            let wv = r.f64s(b"WVAL")?;
            // Checked: crafted counts must not wrap around to the right total.
            let total = counts.iter().try_fold(0usize, |s, &c| if c > nb { None } else { s.checked_add(c) });
            if counts.len() != nv
                || total != Some(wb.len())
                || wb.len() != wv.len()
                || wb.iter().any(|&b| b >= nb)
                || wv.iter().any(|w| !(w.is_finite() && *w >= 0.0))
            {
                return Err(bad("skinning weights"));
            }
            let mut influences: Vec<Vec<(usize, f64)>> = Vec::with_capacity(nv);
            let mut k = 0;
            for &cnt in &counts {
                influences.push((k..k + cnt).map(|i| (wb[i], wv[i])).collect());
                k += cnt;
            }
            // Training renormalises every row to sum to one; a row that does not (empty, all
            // zero) would skin its vertex to the origin, and an exporter would write 0/0.
            if let Some(v) = influences.iter().position(|row| (row.iter().map(|e| e.1).sum::<f64>() - 1.0).abs() > 1e-6) {
                return Err(Error::Format(format!("model file: the skinning weights of vertex {v} do not sum to one (a damaged or hand-made model file?)")));
            }
            let weights = SkinningWeights { influences, n_bones: nb };
            let lbs_errors = r.f64s(b"LBSE")?;
            if lbs_errors.len() != n_examples || nb == 0 || nb > faces.len() {
                return Err(bad("bone count or LBS errors"));
            }
            let mut bones = Vec::with_capacity(nb);
            for _ in 0..nb {
                let inputs = r.usizes(b"BINP")?;
                let example_x = r.f64s(b"BEXX")?;
                let q = r.f64s(b"BEXQ")?;
                let sigma = r.f64(b"BSIG")?;
                if !(sigma > 0.0 && sigma.is_finite()) {
                    return Err(bad("a bone's heat-kernel width"));
                }
                let n_models = r.usize(b"BNMO")?;
                if inputs.iter().any(|&s| s >= controls.len())
                    || example_x.len() != n_examples * 3 * inputs.len()
                    || q.len() != 4 * n_examples
                    || example_x.iter().any(|x| !x.is_finite())
                {
                    return Err(bad("a bone's inputs"));
                }
                // Stored unit quaternions are taken as they are (no renormalisation), so a
                // reloaded model predicts bit for bit what the saved one did.
                let example_q = q
                    .chunks_exact(4)
                    .map(|c| {
                        let q = Quaternion::new(c[0], c[1], c[2], c[3]);
                        ((q.norm() - 1.0).abs() < 1e-9).then(|| UnitQuaternion::new_unchecked(q)).ok_or_else(|| bad("a bone rotation"))
                    })
                    .collect::<Result<Vec<_>>>()?;
                let mut models = Vec::with_capacity(n_models.min(n_examples));
                for _ in 0..n_models {
                    let m = KccaRegressor::read(&mut r)?;
                    if m.input_dim() != 3 * inputs.len() || m.output_dim() != 4 {
                        return Err(bad("a bone regressor's dimensions"));
                    }
                    models.push(m);
                }
                if models.len() != if method.pose_local() { n_examples } else { 1 } {
                    return Err(bad("the number of bone regressors"));
                }
                let example_t = triples(r.f64s(b"BEXT")?).ok_or_else(|| bad("bone translations"))?;
                let n_t = r.usize(b"BNTM")?;
                if example_t.len() != n_examples
                    || example_t.iter().flatten().any(|x| !x.is_finite())
                    || n_t != if translation_prior > 0.0 { models.len() } else { 0 }
                {
                    return Err(bad("bone translation regressors"));
                }
                let mut t_models = Vec::with_capacity(n_t);
                for _ in 0..n_t {
                    let m = KccaRegressor::read(&mut r)?;
                    if m.input_dim() != 3 * inputs.len() || m.output_dim() != 3 {
                        return Err(bad("a bone translation regressor's dimensions"));
                    }
                    t_models.push(m);
                }
                let example_t = example_t.into_iter().map(Vector3::from).collect();
                bones.push(BoneModel { inputs, example_x, example_q, sigma, models, example_t, t_models });
            }
            let poisson = PoissonTranslation::new(&rest, &mesh.edges(), &weights.influences, nb, &controls, beta, translation_prior)?;
            let stretch = if method.stretch() {
                Some(EdgeStretch::read(&mut r, poisson.edge_order(), n_examples, 3 * controls.len())?)
            } else {
                None
            };
            let groups = kernel_groups(&bones);
            let heads = BoneHeads::new(&bones, &groups, method.pose_local());
            let lbs = LbsOperator::new(&weights).map_err(|e| Error::Format(format!("model file: skinning weights: {e}")))?;
            Predictor::Bones(BoneRig { face_bone, weights, lbs, bones, lbs_errors, poisson, stretch, groups, heads })
        } else {
            let regressor = match method {
                Method::Ridge => VertexRegressor::Ridge(RidgeRegressor::read(&mut r)?),
                _ => VertexRegressor::Rbf(RbfRegressor::read(&mut r)?),
            };
            let (dx, dy) = (regressor.get().input_dim(), regressor.get().output_dim());
            let examples = triples(r.f64s(b"VEXM")?).ok_or_else(|| bad("example vertices"))?;
            if dx != 3 * controls.len() || dy != n_examples || examples.len() != n_examples * nv || examples.iter().flatten().any(|x| !x.is_finite()) {
                return Err(bad("baseline regressor dimensions"));
            }
            Predictor::Vertex { regressor, examples }
        };
        // The fine-scale layer is an optional trailing section: files without it still load.
        let details = if r.next_is(b"DLVL") {
            let bone_dim = match &predictor {
                Predictor::Bones(rig) => Some(BONE_FEATURES * rig.bones.len()),
                Predictor::Vertex { .. } => None,
            };
            Some(DetailLayer::read(&mut r, &faces, nv, n_examples, 3 * controls.len(), bone_dim)?)
        } else {
            None
        };
        r.finish()?;
        Ok(Model { method, rest, faces, controls, kc, kp, beta, max_influences, sigma_scale, translation_prior, n_examples, predictor, details })
    }
}

/// Values per bone in the cascaded detail mode's input: the rotation (9, row-major) and the
/// translation over the rest pose's largest bounding-box side (3).
const BONE_FEATURES: usize = 12;

/// Per-frame times of a detailed synthesis, in seconds.
#[derive(Debug, Clone, Copy, Default)]
pub struct DetailedStageTimes {
    /// The large-scale stages.
    pub base: StageTimes,
    /// Subdivision, normals and displacement (Eq. 4).
    pub detail: DetailTimes,
}

/// The fine-scale layer of a model (§5, §6.2, Eq. 4); see [`crate::detail_layer`].
impl Model {
    /// Trains a model with a detail layer.
    ///
    /// `examples`, `faces`, `controls`, `reference` and `options` are those of [`Model::fit`].
    /// With [`DetailSource::Meshes`] (#F detailed meshes, in the examples' order and frame)
    /// the large-scale model is trained on `examples` as they are; with
    /// [`DetailSource::Smooth`] it is trained on the smoothed examples (control points
    /// pinned, so the control vectors keep their meaning), the paper's low-res smooth bases,
    /// and the detail is what smoothing removed.
    pub fn fit_detailed(
        examples: &[Vec<Vec3>],
        faces: &[[usize; 3]],
        controls: &[usize],
        reference: usize,
        options: &ModelOptions,
        source: &DetailSource,
        detail_options: &DetailOptions,
    ) -> Result<Model> {
        detail_options.validate()?;
        options.validate()?;
        if examples.is_empty() {
            return Err(Error::InvalidInput("training needs at least one example".into()));
        }
        if reference >= examples.len() {
            return Err(Error::IndexOutOfRange { what: "reference example", index: reference, len: examples.len() });
        }
        let nv = examples[reference].len();
        crate::mesh::validate_faces(faces, nv)?;
        validate_controls(controls, nv)?;
        let (bases, targets, smoothing): (Vec<Vec<Vec3>>, Vec<DetailMesh>, _) = match source {
            DetailSource::Smooth(t) => {
                t.validate()?;
                for (f, ex) in examples.iter().enumerate() {
                    if ex.len() != nv {
                        return Err(Error::InvalidInput(format!("example {f} has {} vertices, the reference has {nv}", ex.len())));
                    }
                }
                let bases = examples
                    .par_iter()
                    .enumerate()
                    .map(|(f, ex)| taubin_smoothing(ex, faces, controls, t).map_err(|e| Error::InvalidInput(format!("example {f}: {e}"))))
                    .collect::<Result<Vec<_>>>()?;
                (bases, examples.iter().map(|ex| DetailMesh { vertices: ex, faces }).collect(), Some(*t))
            }
            DetailSource::Meshes(m) => {
                if m.len() != examples.len() {
                    return Err(Error::ShapeMismatch { what: "detail meshes (one per example)", expected: examples.len(), got: m.len() });
                }
                (examples.to_vec(), m.clone(), None)
            }
        };
        let mut model = Model::fit(&bases, faces, controls, reference, options)?;
        let order: Vec<usize> = std::iter::once(reference).chain((0..examples.len()).filter(|&i| i != reference)).collect();
        let ordered: Vec<Vec<Vec3>> = order.iter().map(|&i| bases[i].clone()).collect();
        let ordered_targets: Vec<DetailMesh> = order.iter().map(|&i| targets[i]).collect();
        let control_x: Vec<f64> = ordered.iter().flat_map(|ex| controls.iter().flat_map(move |&c| ex[c])).collect();
        let length = model.rest_length();
        let bone_x: Option<Vec<f64>> = match &model.predictor {
            Predictor::Bones(rig) => Some(
                (0..ordered.len())
                    .flat_map(|f| {
                        rig.bones.iter().flat_map(move |b| bone_feature(&b.example_q[f].to_rotation_matrix().into_inner(), &b.example_t[f], length))
                    })
                    .collect(),
            ),
            Predictor::Vertex { .. } => None,
        };
        model.details = Some(DetailLayer::fit(&ordered, faces, &ordered_targets, &control_x, bone_x.as_deref(), smoothing, detail_options)?);
        Ok(model)
    }

    /// Whether the model has a fine-scale layer.
    pub fn has_details(&self) -> bool {
        self.details.is_some()
    }

    /// The fine-scale layer, if any.
    pub fn details(&self) -> Option<&DetailLayer> {
        self.details.as_ref()
    }

    /// Loop levels of the detailed mesh, if the model has details.
    pub fn detail_levels(&self) -> Option<usize> {
        self.details.as_ref().map(|d| d.levels())
    }

    /// The detailed mesh's triangles (4^levels × #T), if the model has details.
    pub fn detailed_faces(&self) -> Option<&[[usize; 3]]> {
        self.details.as_ref().map(|d| d.faces())
    }

    /// Synthesises the base (#V) and the detailed mesh (#V_fine) for control positions `c`
    /// (#K) with the displacements of `mode` (Eq. 4).
    pub fn synthesize_detailed(&self, c: &[Vec3], mode: DetailMode) -> Result<(Vec<Vec3>, Vec<Vec3>)> {
        self.synthesize_detailed_timed(c, mode).map(|(b, d, _)| (b, d))
    }

    /// [`Self::synthesize_detailed`] with the time of every stage.
    pub fn synthesize_detailed_timed(&self, c: &[Vec3], mode: DetailMode) -> Result<(Vec<Vec3>, Vec<Vec3>, DetailedStageTimes)> {
        let layer = self.details.as_ref().ok_or_else(|| Error::InvalidInput("this model has no detail layer (train it with details)".into()))?;
        let (mut base, mut detailed) = (vec![[0.0; 3]; self.rest.len()], vec![[0.0; 3]; layer.n_detailed()]);
        let times = self.synthesize_detailed_into(c, mode, &mut base, &mut detailed)?;
        Ok((base, detailed, times))
    }

    /// [`Self::synthesize_detailed_timed`] into the caller's arrays: `base` (#V) and
    /// `detailed` (#V_fine), e.g. arrays handed out once per frame without a copy.
    pub fn synthesize_detailed_into(&self, c: &[Vec3], mode: DetailMode, base: &mut [Vec3], detailed: &mut [Vec3]) -> Result<DetailedStageTimes> {
        let layer = self.details.as_ref().ok_or_else(|| Error::InvalidInput("this model has no detail layer (train it with details)".into()))?;
        let cascaded = mode == DetailMode::Cascaded;
        if cascaded && !layer.has_cascaded() {
            return Err(Error::InvalidInput(format!("the cascaded detail mode needs a bone method; this model's method is {}", self.method.name())));
        }
        if base.len() != self.rest.len() {
            return Err(Error::ShapeMismatch { what: "base output vertex count", expected: self.rest.len(), got: base.len() });
        }
        let (times, detail) = if let Predictor::Bones(rig) = &self.predictor {
            // The rig frame applied: skinning, then the detail by the frame's weights.
            self.check_controls(c)?;
            let (frame, mut times) = self.rig_frame_timed(c, Some(mode))?;
            let t2 = Instant::now();
            rig.lbs.apply_into(&self.rest, &frame.pose_from_rest, base);
            times.skinning = t2.elapsed().as_secs_f64();
            (times, layer.synthesize_weighted_into(base, mode, frame.detail.as_ref().map(|d| d.weights.as_slice()), detailed)?)
        } else {
            let (b, times, _) = self.synthesize_base(c, false)?;
            base.copy_from_slice(&b);
            let x: Vec<f64> = c.iter().flatten().copied().collect();
            let weights = layer.blend_weights(mode, &x, None)?;
            (times, layer.synthesize_weighted_into(base, mode, weights.as_deref(), detailed)?)
        };
        check_finite(base, "vertex")?;
        let (detail, finite) = detail;
        if !finite {
            check_finite(detailed, "detailed vertex")?;
        }
        Ok(DetailedStageTimes { base: times, detail })
    }

    /// The detailed mesh as an engine rig for `mode` ([`BlendShapeRig`]): weights cut to
    /// `max_influences` (None: the model's own limit). Errors for the vertex baselines and
    /// models without details.
    pub fn blend_shape_rig(&self, mode: DetailMode, max_influences: Option<usize>) -> Result<BlendShapeRig> {
        let rig = self.bone_rig()?;
        let layer = self.details.as_ref().ok_or_else(|| Error::InvalidInput("this model has no detail layer (train it with details)".into()))?;
        if mode == DetailMode::Cascaded && !layer.has_cascaded() {
            return Err(Error::InvalidInput("the cascaded detail mode needs a bone method".into()));
        }
        BlendShapeRig::new(&self.rest, &rig.weights, layer, mode, max_influences.unwrap_or(self.max_influences))
    }

    /// The rest pose's largest bounding-box side (1 for a degenerate rest).
    fn rest_length(&self) -> f64 {
        let (lo, hi) = crate::mesh::bounding_box(&self.rest);
        let s = (0..3).map(|k| hi[k] - lo[k]).fold(0.0, f64::max);
        if s > 0.0 { s } else { 1.0 }
    }
}

/// One bone's [`BONE_FEATURES`] values.
fn bone_feature(r: &Matrix3<f64>, t: &Vector3<f64>, length: f64) -> [f64; BONE_FEATURES] {
    let mut out = [0.0; BONE_FEATURES];
    for i in 0..3 {
        for j in 0..3 {
            out[3 * i + j] = r[(i, j)];
        }
        out[9 + i] = t[i] / length;
    }
    out
}

impl BoneRig {
    fn fit(mesh: &TriMesh, examples: &[Vec<Vec3>], controls: &[usize], options: &ModelOptions) -> Result<BoneRig> {
        let mut bones = abstract_bones(mesh, examples, &BoneOptions { n_bones: options.n_bones, ..Default::default() })?;
        let skin = SkinningOptions { max_influences: options.max_influences, ..Default::default() };
        let mut weights = skinning_weights(mesh, examples, &bones, &skin)?;
        for _ in 0..options.refits {
            refit_bone_transforms(mesh, examples, &weights, &mut bones.transforms, 2)?;
            weights = skinning_weights(mesh, examples, &bones, &skin)?;
        }
        let errors = lbs_errors(mesh, &weights, &bones.transforms, examples)?;
        let nb = bones.n_bones;

        let inputs: Vec<Vec<usize>> = if options.method.geometry_local() {
            // Edge-path distances, not the heat method: see `edge_path_distances`.
            let centres = bone_centre_vertices(mesh, &bones.face_bone, nb)?;
            let distances = edge_path_distances(mesh, controls)?;
            geometry_local_controls(&distances, &centres, options.kc)?
        } else {
            vec![(0..controls.len()).collect(); nb]
        };
        let models = (0..nb)
            .into_par_iter()
            .map(|j| BoneModel::fit(&bones, j, inputs[j].clone(), examples, controls, options))
            .collect::<Result<Vec<_>>>()?;
        let poisson = PoissonTranslation::new(mesh.vertices(), &mesh.edges(), &weights.influences, nb, controls, options.beta, options.translation_prior)?;
        let stretch = if options.method.stretch() {
            let rotations: Vec<Vec<Matrix3<f64>>> = bones.transforms.iter().map(|t| t.iter().map(|b| b.rotation).collect()).collect();
            let x: Vec<f64> = examples.iter().flat_map(|ex| controls.iter().flat_map(move |&c| ex[c])).collect();
            Some(EdgeStretch::fit(examples, &rotations, &x, &poisson)?)
        } else {
            None
        };
        let groups = kernel_groups(&models);
        let heads = BoneHeads::new(&models, &groups, options.method.pose_local());
        let lbs = LbsOperator::new(&weights)?;
        Ok(BoneRig { face_bone: bones.face_bone, weights, lbs, bones: models, lbs_errors: errors, poisson, stretch, groups, heads })
    }

    /// A global (not pose-local) bone `j`: its one model, predicting the rotation itself,
    /// from the input `x` and that model's kernel vector `k` (summing to `k_sum`), read from
    /// [`Self::heads`] (the same bits as the models').
    fn predict_single(&self, j: usize, x: &[f64], k: &[f64], k_sum: f64) -> (UnitQuaternion<f64>, Option<Vector3<f64>>) {
        let mut out = [0.0; 4];
        let mut out_t = [0.0; 3];
        let (head, t_head) = self.heads.get(j, 0);
        KccaRegressor::predict_from_head(head, k, k_sum, &mut out);
        let t = match t_head {
            TranslationHead::Absent => None,
            TranslationHead::Shared(a, b) => {
                KccaRegressor::predict_from_head(self.heads.slice(a, b), k, k_sum, &mut out_t);
                Some(Vector3::from(out_t))
            }
            TranslationHead::Own => {
                self.bones[j].t_models[0].predict_into(x, &mut out_t);
                Some(Vector3::from(out_t))
            }
        };
        (from_vec4(out).unwrap_or_else(|_| UnitQuaternion::identity()), t)
    }

    /// Every bone's predicted rotation for control positions `c` (#K), #B, and with a
    /// translation prior the predicted translations.
    fn predict(&self, c: &[Vec3], kp: usize, pose_local: bool) -> (Vec<Matrix3<f64>>, Option<Vec<Vector3<f64>>>) {
        type Prediction = (UnitQuaternion<f64>, Option<Vector3<f64>>);
        // Each group's predictions go to its own slice of one array in group order (the
        // groups partition the bones), and each worker reuses its input and kernel buffers:
        // no allocation per group (a frame has about one group per bone).
        let mut flat: Vec<Prediction> = vec![(UnitQuaternion::identity(), None); self.bones.len()];
        let mut slices: Vec<&mut [Prediction]> = Vec::with_capacity(self.groups.len());
        let mut rest = flat.as_mut_slice();
        for members in &self.groups {
            let (head, tail) = std::mem::take(&mut rest).split_at_mut(members.len());
            slices.push(head);
            rest = tail;
        }
        slices.into_par_iter().zip(self.groups.par_iter()).enumerate().for_each_init(
            || (Vec::new(), Vec::new()),
            |(x, k), (g, (out, members))| {
                let leader = &self.bones[members[0]];
                if !pose_local {
                    // One model per bone, all with the leader's centres: one kernel step.
                    x.clear();
                    for &s in &leader.inputs {
                        x.extend_from_slice(&c[s]);
                    }
                    k.clear();
                    k.resize(leader.models[0].n_samples(), 0.0);
                    let (a, b) = self.heads.kernels[g];
                    let k_sum = KccaRegressor::kernel_from_head(self.heads.slice(a, b), x, k);
                    for (o, &j) in out.iter_mut().zip(members) {
                        *o = self.predict_single(j, x, k, k_sum);
                    }
                    return;
                }
                let frame = leader.pose_frame(c, kp);
                for (o, &j) in out.iter_mut().zip(members) {
                    *o = self.bones[j].predict_with(&self.heads, j, &frame);
                }
            },
        );
        let mut rotations = vec![Matrix3::identity(); self.bones.len()];
        let mut prior = vec![None; self.bones.len()];
        for (&j, (q, t)) in self.groups.iter().flatten().zip(flat) {
            rotations[j] = q.to_rotation_matrix().into_inner();
            prior[j] = t;
        }
        (rotations, prior.into_iter().collect::<Option<Vec<_>>>())
    }
}

/// What all bones of one control set share for one frame (Eq. 3): the input vector, the
/// `kp` nearest example poses with their heat-kernel weights, and each of those poses'
/// local-model kernel vector.
struct PoseFrame {
    x: Vec<f64>,
    near: Vec<usize>,
    weights: Vec<f64>,
    /// Per nearest pose: `k(x, x_i)` over its model's centres, and their sum.
    kernels: Vec<(Vec<f64>, f64)>,
}

/// Groups of bones (#groups lists of bone indices, each sorted, first = leader) whose
/// models have the same inputs and, model by model, the same centres and kernel width, so
/// that a kernel vector computed with the leader's model is exact for every member. Built
/// by construction at training; checked again on loading, so a file that breaks it only
/// loses speed, never correctness.
fn kernel_groups(bones: &[BoneModel]) -> Vec<Vec<usize>> {
    let mut by_inputs: std::collections::BTreeMap<&[usize], Vec<usize>> = std::collections::BTreeMap::new();
    for (j, b) in bones.iter().enumerate() {
        by_inputs.entry(b.inputs.as_slice()).or_default().push(j);
    }
    let mut groups = Vec::new();
    for members in by_inputs.into_values() {
        let leader = &bones[members[0]];
        let (same, alone): (Vec<usize>, Vec<usize>) = members.iter().partition(|&&j| {
            let b = &bones[j];
            b.models.len() == leader.models.len()
                && b.example_x == leader.example_x
                && b.sigma.to_bits() == leader.sigma.to_bits()
                && b.models.iter().zip(&leader.models).all(|(m, l)| m.shares_kernel_with(l))
        });
        groups.push(same);
        groups.extend(alone.into_iter().map(|j| vec![j]));
    }
    groups.sort();
    groups
}

impl BoneModel {
    fn fit(bones: &AbstractBones, j: usize, inputs: Vec<usize>, examples: &[Vec<Vec3>], controls: &[usize], options: &ModelOptions) -> Result<BoneModel> {
        let n = examples.len();
        let dx = 3 * inputs.len();
        let example_x: Vec<f64> = examples.iter().flat_map(|ex| inputs.iter().flat_map(move |&s| ex[controls[s]])).collect();
        let identity = UnitQuaternion::identity();
        let example_q: Vec<UnitQuaternion<f64>> = bones
            .transforms
            .iter()
            .map(|t| hemisphere_aligned(&UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(t[j].rotation)), &identity))
            .collect();
        let example_t: Vec<Vector3<f64>> = bones.transforms.iter().map(|t| t[j].translation).collect();
        let x_of = |i: usize| &example_x[i * dx..(i + 1) * dx];
        let dist = |a: usize, b: usize| squared_distance(x_of(a), x_of(b)).sqrt();
        // σ of Eq. (2): the mean distance from each example to its nearest other example.
        let sigma = if n > 1 {
            let nearest: f64 = (0..n).map(|i| (0..n).filter(|&l| l != i).map(|l| dist(i, l)).fold(f64::INFINITY, f64::min)).sum();
            let s = options.sigma_scale * nearest / n as f64;
            if s > 0.0 { s } else { 1.0 }
        } else {
            1.0
        };
        let with_t = options.translation_prior > 0.0;
        let mut models = Vec::new();
        let mut t_models = Vec::new();
        if options.method.pose_local() {
            for i in 0..n {
                let neighbours = nearest(&example_x, dx, x_of(i), options.kp.min(n));
                let x: Vec<f64> = neighbours.iter().flat_map(|&l| x_of(l).iter().copied()).collect();
                let y: Vec<f64> = neighbours
                    .iter()
                    .flat_map(|&l| to_vec4(&hemisphere_aligned(&relative_rotation(&example_q[i], &example_q[l]), &identity)))
                    .collect();
                models.push(KccaRegressor::fit(&x, &y, neighbours.len(), options.kcca)?);
                if with_t {
                    // T_i⁻¹ T_l = (R_iᵀ R_l, R_iᵀ (t_l − t_i)): the translation in pose i's frame.
                    let inv = example_q[i].inverse();
                    let yt: Vec<f64> = neighbours.iter().flat_map(|&l| (inv * (example_t[l] - example_t[i])).data.0[0]).collect();
                    t_models.push(KccaRegressor::fit(&x, &yt, neighbours.len(), options.kcca)?);
                }
            }
        } else {
            let y: Vec<f64> = example_q.iter().flat_map(to_vec4).collect();
            models.push(KccaRegressor::fit(&example_x, &y, n, options.kcca)?);
            if with_t {
                let yt: Vec<f64> = example_t.iter().flat_map(|t| t.data.0[0]).collect();
                t_models.push(KccaRegressor::fit(&example_x, &yt, n, options.kcca)?);
            }
        }
        Ok(BoneModel { inputs, example_x, example_q, sigma, models, example_t, t_models })
    }

    /// The shared part of Eq. (3) for this bone's control set (see [`PoseFrame`]).
    fn pose_frame(&self, c: &[Vec3], kp: usize) -> PoseFrame {
        let x: Vec<f64> = self.inputs.iter().flat_map(|&s| c[s]).collect();
        let dx = x.len();
        let n = self.example_q.len();
        let mut d2: Vec<(f64, usize)> = (0..n).map(|l| (squared_distance(&x, &self.example_x[l * dx..(l + 1) * dx]), l)).collect();
        d2.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        d2.truncate(kp.min(n));
        // Shift by the nearest distance: the normalised weights are the same, but a query
        // far from every example no longer underflows to all-zero weights.
        let d0 = d2[0].0;
        let two_s2 = 2.0 * self.sigma * self.sigma;
        let weights = d2.iter().map(|&(d, _)| (-(d - d0) / two_s2).exp()).collect();
        let near: Vec<usize> = d2.iter().map(|e| e.1).collect();
        let kernels = near
            .iter()
            .map(|&l| {
                let m = &self.models[l];
                let mut k = vec![0.0; m.n_samples()];
                let sum = m.kernel_into(&x, &mut k);
                (k, sum)
            })
            .collect();
        PoseFrame { x, near, weights, kernels }
    }

    /// Eq. (3): the heat-kernel blend of the `kp` nearest poses' local predictions, each
    /// brought from its pose's frame to the rest frame (`q_l · d_l(c)`).
    /// `heads`: this bone's (`j`) heads, as [`BoneRig::predict_single`].
    fn predict_with(&self, heads: &BoneHeads, j: usize, frame: &PoseFrame) -> (UnitQuaternion<f64>, Option<Vector3<f64>>) {
        let mut out = [0.0; 4];
        let mut out_t = [0.0; 3];
        let mut qs = Vec::with_capacity(frame.near.len());
        let mut t_sum = Vector3::zeros();
        for (&l, (k, k_sum)) in frame.near.iter().zip(&frame.kernels) {
            let (head, t_head) = heads.get(j, l);
            KccaRegressor::predict_from_head(head, k, *k_sum, &mut out);
            let local = from_vec4(out).unwrap_or_else(|_| UnitQuaternion::identity());
            qs.push(self.example_q[l] * local);
            if let Some(m) = self.t_models.get(l) {
                // T_l · T_rel: t = t_l + R_l Δt.
                match t_head {
                    TranslationHead::Shared(a, b) => KccaRegressor::predict_from_head(heads.slice(a, b), k, *k_sum, &mut out_t),
                    _ => m.predict_into(&frame.x, &mut out_t),
                }
                let w = frame.weights[qs.len() - 1];
                t_sum += w * (self.example_t[l] + self.example_q[l] * Vector3::from(out_t));
            }
        }
        let t = (!self.t_models.is_empty()).then(|| t_sum / frame.weights.iter().sum::<f64>());
        (blend(&qs, &frame.weights).unwrap_or(qs[0]), t)
    }
}

/// Indices of the `k` rows of `rows` (#F × `dim`) nearest to `x`, nearest first, ties by index.
fn nearest(rows: &[f64], dim: usize, x: &[f64], k: usize) -> Vec<usize> {
    let n = rows.len() / dim;
    let mut idx: Vec<(f64, usize)> = (0..n).map(|l| (squared_distance(x, &rows[l * dim..(l + 1) * dim]), l)).collect();
    idx.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    idx.into_iter().take(k).map(|e| e.1).collect()
}

fn squared_distance(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(p, q)| (p - q) * (p - q)).sum()
}

/// `v` unchanged when every coordinate is finite, else a numerical error naming the first
/// vertex: no NaN leaves the library, whatever a (checksum-valid, crafted) model holds.
fn finite_synthesis(v: Vec<Vec3>, what: &str) -> Result<Vec<Vec3>> {
    check_finite(&v, what)?;
    Ok(v)
}

/// Errors naming the first non-finite point of a synthesis.
fn check_finite(v: &[Vec3], what: &str) -> Result<()> {
    match v.iter().position(|q| q.iter().any(|x| !x.is_finite())) {
        None => Ok(()),
        Some(i) => Err(Error::Numerical(format!(
            "synthesis gave a non-finite {what} {i}: the model's values overflow for this pose (a damaged or hand-made model file?)"
        ))),
    }
}

fn triples(flat: Vec<f64>) -> Option<Vec<Vec3>> {
    (flat.len() % 3 == 0).then(|| flat.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect())
}

fn validate_controls(controls: &[usize], nv: usize) -> Result<()> {
    if controls.is_empty() {
        return Err(Error::InvalidInput("the model needs at least one control point".into()));
    }
    let mut seen = std::collections::HashMap::new();
    for (k, &c) in controls.iter().enumerate() {
        if c >= nv {
            return Err(Error::IndexOutOfRange { what: "control vertex", index: c, len: nv });
        }
        if let Some(first) = seen.insert(c, k) {
            return Err(Error::InvalidInput(format!("control vertex {c} is listed twice (control points {first} and {k})")));
        }
    }
    Ok(())
}

/// Another control weight `β` for the same trained model (§8, Fig. 11: 3.0 for keyframes,
/// 0.3 for noisy capture).
impl Model {
    /// A copy of this model whose Poisson translation solve (§6.1.3) uses `beta` (> 0,
    /// finite). The rotation regressors, weights and stretch model are reused as trained;
    /// only the normal matrix is rebuilt and factorised again. The vertex baselines have no
    /// translation solve: for them only the stored value changes.
    pub fn with_beta(&self, beta: f64) -> Result<Model> {
        if !(beta > 0.0 && beta.is_finite()) {
            return Err(Error::InvalidInput(format!("the control weight β must be positive and finite, got {beta}")));
        }
        // A deep copy through the model format (exact: a reloaded model predicts bit for bit
        // what the saved one did), then only the β-dependent factorisation is redone.
        let mut copy = Model::from_bytes(&self.to_bytes())?;
        copy.beta = beta;
        if let Predictor::Bones(rig) = &mut copy.predictor {
            let edges = TriMesh::new(copy.rest.clone(), copy.faces.clone())?.edges();
            rig.poisson = PoissonTranslation::new(&copy.rest, &edges, &rig.weights.influences, rig.weights.n_bones, &copy.controls, beta, copy.translation_prior)?;
        }
        Ok(copy)
    }
}

/// The training examples' control positions, for filling occluded markers (§8).
impl Model {
    /// Each training example's control positions, #F × #K (reference first, in the rest
    /// frame), gathered from what the model stores: the bones' input vectors (every control
    /// that is an input of some bone) or the baselines' example meshes. `None` when some
    /// control is the input of no bone (a geometry-local model can leave one out).
    pub fn example_controls(&self) -> Option<Vec<Vec<Vec3>>> {
        let k = self.controls.len();
        match &self.predictor {
            Predictor::Vertex { examples, .. } => {
                let nv = self.rest.len();
                Some((0..self.n_examples).map(|f| self.controls.iter().map(|&c| examples[f * nv + c]).collect()).collect())
            }
            Predictor::Bones(rig) => {
                let mut out = vec![vec![[f64::NAN; 3]; k]; self.n_examples];
                let mut seen = vec![false; k];
                for bone in &rig.bones {
                    let d = 3 * bone.inputs.len();
                    for (f, row) in out.iter_mut().enumerate() {
                        for (i, &slot) in bone.inputs.iter().enumerate() {
                            let x = &bone.example_x[f * d + 3 * i..f * d + 3 * i + 3];
                            row[slot] = [x[0], x[1], x[2]];
                        }
                    }
                    bone.inputs.iter().for_each(|&slot| seen[slot] = true);
                }
                seen.iter().all(|&s| s).then_some(out)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A bar along x (a 2 × 2 cross-section tube of `n` rings), bent at its middle by
    /// `angle` about z with a smooth blend over the joint: two rigid halves.
    fn bar(n: usize, angle: f64) -> (Vec<Vec3>, Vec<[usize; 3]>) {
        let ring = [[0.0, -0.1, -0.1], [0.0, 0.1, -0.1], [0.0, 0.1, 0.1], [0.0, -0.1, 0.1]];
        let mut v = Vec::new();
        for i in 0..n {
            let x = i as f64 / (n - 1) as f64 * 2.0;
            // blend factor: 0 on the left half, 1 on the right, smooth in between
            let s = ((x - 0.9) / 0.2).clamp(0.0, 1.0);
            let a = angle * (s * s * (3.0 - 2.0 * s));
            for r in ring {
                let (px, py) = (x - 1.0, r[1]);
                let (c, sn) = (a.cos(), a.sin());
                v.push([1.0 + c * px - sn * py, sn * px + c * py, r[2]]);
            }
        }
        let mut f = Vec::new();
        for i in 0..n - 1 {
            for k in 0..4 {
                let (a, b) = (4 * i + k, 4 * i + (k + 1) % 4);
                let (c, d) = (a + 4, b + 4);
                f.push([a, b, d]);
                f.push([a, d, c]);
            }
        }
        // caps
        f.push([0, 2, 1]);
        f.push([0, 3, 2]);
        let l = 4 * (n - 1);
        f.push([l, l + 1, l + 2]);
        f.push([l, l + 2, l + 3]);
        (v, f)
    }

    fn training_set() -> (Vec<Vec<Vec3>>, Vec<[usize; 3]>, Vec<usize>) {
        let n = 21;
        let angles = [0.0, 0.3, 0.6, 0.9, -0.4, 1.2, -0.8];
        let faces = bar(n, 0.0).1;
        let examples: Vec<Vec<Vec3>> = angles.iter().map(|&a| bar(n, a).0).collect();
        // controls: both ends and near the joint
        let controls = vec![0, 2, 4 * 5, 4 * 15 + 1, 4 * (n - 1), 4 * (n - 1) + 2];
        (examples, faces, controls)
    }

    fn options(method: Method) -> ModelOptions {
        ModelOptions { method, n_bones: Some(6), kc: 4, kp: 4, ..Default::default() }
    }

    fn gather(v: &[Vec3], controls: &[usize]) -> Vec<Vec3> {
        controls.iter().map(|&c| v[c]).collect()
    }

    /// Every bone's rotation (and prior translation) straight from its own models: the
    /// kernel and the head of each, as before [`BoneHeads`] (the reference it must equal).
    fn predict_from_the_models(rig: &BoneRig, c: &[Vec3], kp: usize, pose_local: bool) -> Vec<(UnitQuaternion<f64>, Option<Vector3<f64>>)> {
        rig.bones
            .iter()
            .map(|b| {
                let x: Vec<f64> = b.inputs.iter().flat_map(|&s| c[s]).collect();
                let (near, weights): (Vec<usize>, Vec<f64>) = if pose_local {
                    let f = b.pose_frame(c, kp);
                    (f.near, f.weights)
                } else {
                    (vec![0], vec![1.0])
                };
                let (mut qs, mut t_sum) = (Vec::new(), Vector3::zeros());
                for (&l, &w) in near.iter().zip(&weights) {
                    let (mut out, mut out_t) = ([0.0; 4], [0.0; 3]);
                    let mut k = vec![0.0; b.models[l].n_samples()];
                    let k_sum = b.models[l].kernel_into(&x, &mut k);
                    b.models[l].predict_from_kernel(&k, k_sum, &mut out);
                    let local = from_vec4(out).unwrap_or_else(|_| UnitQuaternion::identity());
                    if let Some(m) = b.t_models.get(l) {
                        m.predict_into(&x, &mut out_t);
                    }
                    if pose_local {
                        qs.push(b.example_q[l] * local);
                        t_sum += w * (b.example_t[l] + b.example_q[l] * Vector3::from(out_t));
                    } else {
                        qs.push(local);
                        t_sum = Vector3::from(out_t);
                    }
                }
                let q = if pose_local { blend(&qs, &weights).unwrap_or(qs[0]) } else { qs[0] };
                let t = (!b.t_models.is_empty()).then(|| if pose_local { t_sum / weights.iter().sum::<f64>() } else { t_sum });
                (q, t)
            })
            .collect()
    }

    #[test]
    fn contiguous_heads_give_the_models_own_predictions_bit_for_bit() {
        let (ex, f, c) = training_set();
        for method in [Method::GeometryLocal, Method::Local, Method::Global, Method::GeometryStretch] {
            for translation_prior in [0.0, 0.5] {
                let m = Model::fit(&ex, &f, &c, 0, &ModelOptions { translation_prior, ..options(method) }).unwrap();
                let m = Model::from_bytes(&m.to_bytes()).unwrap();
                let rig = m.bone_rig().unwrap();
                assert_eq!(rig.bones.iter().any(|b| !b.t_models.is_empty()), translation_prior > 0.0);
                for angle in [0.45, -1.0] {
                    let controls = gather(&bar(21, angle).0, &c);
                    let (rotations, prior) = rig.predict(&controls, m.kp, method.pose_local());
                    let reference = predict_from_the_models(rig, &controls, m.kp, method.pose_local());
                    for (j, (q, t)) in reference.iter().enumerate() {
                        let r = q.to_rotation_matrix().into_inner();
                        assert_eq!(rotations[j].as_slice().iter().map(|x| x.to_bits()).collect::<Vec<_>>(), r.as_slice().iter().map(|x| x.to_bits()).collect::<Vec<_>>(), "{method:?} bone {j}");
                        let got = prior.as_ref().map(|p| p[j]);
                        assert_eq!(got.map(|v| v.map(f64::to_bits)), t.map(|v| v.map(f64::to_bits)), "{method:?} bone {j} translation");
                    }
                }
            }
        }
    }

    #[test]
    fn reproduces_training_poses_and_rest() {
        let (ex, f, c) = training_set();
        for method in Method::ALL {
            let m = Model::fit(&ex, &f, &c, 0, &options(method)).unwrap();
            for (i, e) in ex.iter().enumerate() {
                let got = m.synthesize(&gather(e, &c)).unwrap();
                let err = crate::rms_error::rms_error(&got, e, &ex[0]).unwrap();
                assert!(err < 0.01, "{}: example {i} error {err}", method.name());
            }
            let rest = m.synthesize(&gather(&ex[0], &c)).unwrap();
            let err = crate::rms_error::rms_error(&rest, &ex[0], &ex[0]).unwrap();
            assert!(err < 1e-2, "{}: rest error {err}", method.name());
        }
    }

    #[test]
    fn save_load_round_trip_is_bit_exact() {
        let (ex, f, c) = training_set();
        let query = gather(&bar(21, 0.45).0, &c);
        for method in Method::ALL {
            let m = Model::fit(&ex, &f, &c, 0, &options(method)).unwrap();
            let bytes = m.to_bytes();
            let back = Model::from_bytes(&bytes).unwrap();
            let again = back.to_bytes();
            let first = again.iter().zip(&bytes).position(|(a, b)| a != b);
            assert!(again.len() == bytes.len() && first.is_none(), "{}: re-saved model differs at byte {first:?}", method.name());
            let (a, b) = (m.synthesize(&query).unwrap(), back.synthesize(&query).unwrap());
            for (p, q) in a.iter().zip(&b) {
                for k in 0..3 {
                    assert_eq!(p[k].to_bits(), q[k].to_bits());
                }
            }
            let mut cut = bytes.clone();
            cut.truncate(bytes.len() / 2);
            assert!(Model::from_bytes(&cut).is_err());
        }
    }

    #[test]
    fn novel_pose_is_interpolated() {
        let (ex, f, c) = training_set();
        let truth = bar(21, 0.45).0;
        let m = Model::fit(&ex, &f, &c, 0, &options(Method::Local)).unwrap();
        let got = m.synthesize(&gather(&truth, &c)).unwrap();
        let err = crate::rms_error::rms_error(&got, &truth, &ex[0]).unwrap();
        assert!(err < 0.01, "novel pose error {err}");
    }

    #[test]
    fn bad_input_is_an_error() {
        let (ex, f, c) = training_set();
        let m = Model::fit(&ex, &f, &c, 0, &options(Method::Local)).unwrap();
        assert!(matches!(m.synthesize(&gather(&ex[0], &c[..3])), Err(Error::ShapeMismatch { .. })));
        let mut nan = gather(&ex[0], &c);
        nan[2][1] = f64::NAN;
        assert!(matches!(m.synthesize(&nan), Err(Error::NonFinite { index: 2, .. })));
        assert!(Model::fit(&ex, &f, &[0, 0], 0, &options(Method::Local)).err().unwrap().to_string().contains("twice"));
        assert!(Model::fit(&ex, &f, &[0, 100000], 0, &options(Method::Local)).is_err());
        let mut short = ex.clone();
        short[3].pop();
        assert!(Model::fit(&short, &f, &c, 0, &options(Method::Local)).err().unwrap().to_string().contains("example 3"));
        assert!(Method::parse("nope").unwrap_err().to_string().contains("local"));
    }

    #[test]
    fn stretch_aware_edges_reproduce_stretching_examples() {
        // A bar that bends and also stretches along its length: rotations alone cannot
        // explain the edges, so the paper's translation solve drifts; local-stretch does not.
        let n = 21;
        let faces = bar(n, 0.0).1;
        let poses = [(0.0, 1.0), (0.3, 1.15), (0.6, 1.3), (-0.4, 0.85), (0.9, 1.1), (-0.8, 1.25)];
        let examples: Vec<Vec<Vec3>> = poses
            .iter()
            .map(|&(a, s)| bar(n, a).0.into_iter().map(|q| [1.0 + (q[0] - 1.0) * s, q[1], q[2]]).collect())
            .collect();
        let c = vec![0, 2, 4 * 5, 4 * 15 + 1, 4 * (n - 1), 4 * (n - 1) + 2];
        let worst = |method: Method| {
            let m = Model::fit(&examples, &faces, &c, 0, &ModelOptions { n_bones: Some(20), ..options(method) }).unwrap();
            examples
                .iter()
                .map(|e| crate::rms_error::rms_error(&m.synthesize(&gather(e, &c)).unwrap(), e, &examples[0]).unwrap())
                .fold(0.0, f64::max)
        };
        let (plain, ours) = (worst(Method::Local), worst(Method::LocalStretch));
        assert!(ours < 0.5 * plain, "local-stretch {ours} vs local {plain}");
        assert!(ours < 5e-3, "local-stretch training error {ours}");
    }

    /// `bytes` with the 8-byte value after the first `tag` replaced and the checksum redone:
    /// a well-formed file that says something impossible.
    fn patched(bytes: &[u8], tag: &[u8; 4], value: [u8; 8]) -> Vec<u8> {
        patched_at(bytes, tag, 0, value)
    }

    /// Like [`patched`], `skip` bytes further into the field (past an array's length, say).
    fn patched_at(bytes: &[u8], tag: &[u8; 4], skip: usize, value: [u8; 8]) -> Vec<u8> {
        let mut b = bytes.to_vec();
        let at = b.windows(4).position(|w| w == tag).expect("tag present") + 4 + skip;
        b[at..at + 8].copy_from_slice(&value);
        let sum = crate::model_format::checksum(&b[28..]);
        b[20..28].copy_from_slice(&sum.to_le_bytes());
        b
    }

    #[test]
    fn impossible_values_in_a_well_formed_file_are_format_errors() {
        let (ex, f, c) = training_set();
        let bytes = Model::fit(&ex, &f, &c, 0, &options(Method::Local)).unwrap().to_bytes();
        assert!(Model::from_bytes(&patched(&bytes, b"KC  ", 4u64.to_le_bytes())).is_ok());
        for (tag, value) in [
            (b"KP  ", 0u64.to_le_bytes()),
            (b"NEXM", 0u64.to_le_bytes()),
            (b"MAXI", 9u64.to_le_bytes()),
            (b"BETA", f64::NAN.to_le_bytes()),
            (b"BSIG", 0f64.to_le_bytes()),
            (b"TPRI", (-1f64).to_le_bytes()),
            (b"LBSE", 3u64.to_le_bytes()),
        ] {
            let e = Model::from_bytes(&patched(&bytes, tag, value)).err().unwrap_or_else(|| panic!("{} accepted", String::from_utf8_lossy(tag)));
            assert!(matches!(e, Error::Format(_)), "{}: {e}", String::from_utf8_lossy(tag));
        }
        // Non-finite numbers inside arrays: a regressor's projection, a skinning weight.
        for tag in [b"KCpr", b"WVAL"] {
            let e = Model::from_bytes(&patched_at(&bytes, tag, 8, f64::NAN.to_le_bytes())).err();
            assert!(matches!(e, Some(Error::Format(_))), "{}: {e:?}", String::from_utf8_lossy(tag));
        }
        // A weight row that no longer sums to one (zeroed): refused, naming the vertex.
        let e = Model::from_bytes(&patched_at(&bytes, b"WVAL", 8, 0f64.to_le_bytes())).err().expect("a zeroed weight accepted");
        assert!(e.to_string().contains("do not sum to one"), "{e}");
    }

    #[test]
    fn bad_options_fail_before_training() {
        let (ex, f, c) = training_set();
        for bad in [
            ModelOptions { beta: -1.0, ..options(Method::Ridge) },
            ModelOptions { translation_prior: f64::NAN, ..options(Method::Rbf) },
            ModelOptions { n_bones: Some(MAX_BONES + 1), ..options(Method::Local) },
            ModelOptions { max_influences: 0, ..options(Method::Local) },
            ModelOptions { kcca: KccaOptions { width_scale: 0.0, ..KccaOptions::default() }, ..options(Method::Local) },
        ] {
            assert!(matches!(Model::fit(&ex, &f, &c, 0, &bad), Err(Error::InvalidInput(_))), "{bad:?}");
        }
    }

    #[test]
    fn with_beta_equals_training_with_that_beta() {
        let (ex, f, c) = training_set();
        let query = gather(&bar(21, 0.45).0, &c);
        for method in [Method::GeometryStretch, Method::Ridge] {
            let keyframe = Model::fit(&ex, &f, &c, 0, &options(method)).unwrap();
            let capture = keyframe.with_beta(0.3).unwrap();
            assert_eq!(capture.beta(), 0.3);
            assert_eq!(keyframe.beta(), 3.0);
            let trained = Model::fit(&ex, &f, &c, 0, &ModelOptions { beta: 0.3, ..options(method) }).unwrap();
            let (a, b) = (capture.synthesize(&query).unwrap(), trained.synthesize(&query).unwrap());
            let worst = a.iter().zip(&b).flat_map(|(p, q)| (0..3).map(move |k| (p[k] - q[k]).abs())).fold(0.0, f64::max);
            assert!(worst < 1e-9, "{}: {worst}", method.name());
            // The new β is what a saved and reloaded copy uses too.
            assert_eq!(Model::from_bytes(&capture.to_bytes()).unwrap().beta(), 0.3);
            for bad in [0.0, -1.0, f64::NAN, f64::INFINITY] {
                assert!(keyframe.with_beta(bad).err().expect("a bad β is an error").to_string().contains("β"));
            }
        }
        // A lower β follows the controls less tightly (the bone method).
        let m = Model::fit(&ex, &f, &c, 0, &options(Method::GeometryStretch)).unwrap();
        let fit = |m: &Model| {
            let v = m.synthesize(&query).unwrap();
            c.iter().zip(&query).map(|(&k, q)| (0..3).map(|a| (v[k][a] - q[a]).powi(2)).sum::<f64>()).sum::<f64>()
        };
        assert!(fit(&m.with_beta(0.01).unwrap()) >= fit(&m));
    }

    #[test]
    fn example_controls_are_the_training_control_positions() {
        let (ex, f, c) = training_set();
        for method in [Method::GeometryStretch, Method::Global, Method::Ridge] {
            let m = Model::fit(&ex, &f, &c, 0, &options(method)).unwrap();
            let Some(got) = m.example_controls() else {
                // Only a geometry-local model may leave a control out of every bone.
                assert!(method.geometry_local(), "{}", method.name());
                continue;
            };
            assert_eq!(got.len(), ex.len());
            for (g, e) in got.iter().zip(&ex) {
                assert_eq!(g, &gather(e, &c), "{}", method.name());
            }
        }
    }

    #[test]
    fn one_example_with_details_reproduces_its_detail() {
        let (ex, f, c) = training_set();
        let levels = 1;
        let sub = crate::loop_subdivision::LoopSubdivision::new(&f, ex[0].len(), levels).unwrap();
        let fine = sub.apply(&ex[0]);
        let n = crate::normals::VertexNormalsOperator::new(sub.fine_faces(), fine.len()).unwrap().compute(&fine);
        let detail: Vec<Vec3> = fine.iter().zip(&n).map(|(p, nn)| {
            let h = 0.004 * (9.0 * p[0]).sin();
            [p[0] + h * nn[0], p[1] + h * nn[1], p[2] + h * nn[2]]
        }).collect();
        let source = DetailSource::Meshes(vec![DetailMesh { vertices: &detail, faces: sub.fine_faces() }]);
        let m = Model::fit_detailed(&ex[..1], &f, &c, 0, &options(Method::GeometryStretch), &source, &DetailOptions::default()).unwrap();
        assert!(m.has_details() && m.detail_levels() == Some(1) && m.detailed_faces().unwrap() == sub.fine_faces());
        let (base, got) = m.synthesize_detailed(&gather(&ex[0], &c), DetailMode::Predicted).unwrap();
        assert_eq!(base.len(), ex[0].len());
        for (a, b) in got.iter().zip(&detail) {
            for k in 0..3 {
                assert!((a[k] - b[k]).abs() < 1e-6, "{a:?} vs {b:?}");
            }
        }
    }

    #[test]
    fn smooth_details_round_trip_and_modes() {
        let (ex, f, c) = training_set();
        // Wrinkles along the bar that deepen with the bend.
        let wrinkled: Vec<Vec<Vec3>> = ex.iter().enumerate().map(|(i, e)| {
            e.iter().enumerate().map(|(v, q)| {
                let a = 0.01 * (1.0 + i as f64) * if (v / 4) % 2 == 0 { 1.0 } else { -1.0 };
                [q[0], q[1] * (1.0 + a), q[2] * (1.0 + a)]
            }).collect()
        }).collect();
        let source = DetailSource::Smooth(crate::taubin_smoothing::TaubinOptions::default());
        for method in [Method::GeometryStretch, Method::Ridge] {
            let m = Model::fit_detailed(&wrinkled, &f, &c, 0, &options(method), &source, &DetailOptions { levels: 0, ..Default::default() }).unwrap();
            let bytes = m.to_bytes();
            let back = Model::from_bytes(&bytes).unwrap();
            assert_eq!(back.to_bytes(), bytes);
            let q = gather(&wrinkled[3], &c);
            for mode in DetailMode::ALL {
                if mode == DetailMode::Cascaded && method == Method::Ridge {
                    assert!(m.synthesize_detailed(&q, mode).err().unwrap().to_string().contains("bone method"));
                    continue;
                }
                let (b1, d1) = m.synthesize_detailed(&q, mode).unwrap();
                let (b2, d2) = back.synthesize_detailed(&q, mode).unwrap();
                assert!(b1 == b2 && d1 == d2, "{} {}", method.name(), mode.name());
            }
            // A training pose: the detailed prediction is closer to the wrinkled truth than the base.
            let (b, d) = m.synthesize_detailed(&q, DetailMode::Predicted).unwrap();
            let err = |p: &[Vec3]| crate::rms_error::rms_error(p, &wrinkled[3], &wrinkled[0]).unwrap();
            assert!(err(&d) < 0.5 * err(&b), "{}: detailed {} vs base {}", method.name(), err(&d), err(&b));
            // Truncations inside the detail layer are format errors.
            let at = bytes.windows(4).position(|w| w == b"DMEA").unwrap();
            assert!(matches!(Model::from_bytes(&patched_at(&bytes, b"DLVL", 0, 7u64.to_le_bytes())), Err(Error::Format(_))));
            assert!(matches!(Model::from_bytes(&patched_at(&bytes, b"DMEA", 8, f32::NAN.to_bits().to_le_bytes().repeat(2).try_into().unwrap())), Err(Error::Format(_))));
            assert!(at > 0);
        }
        let plain = Model::fit(&ex, &f, &c, 0, &options(Method::Local)).unwrap();
        assert!(!plain.has_details() && plain.synthesize_detailed(&gather(&ex[0], &c), DetailMode::Predicted).is_err());
        let e = Model::fit_detailed(&ex, &f, &c, 0, &options(Method::Local), &DetailSource::Meshes(vec![]), &DetailOptions::default()).err().unwrap();
        assert!(matches!(e, Error::ShapeMismatch { .. }), "{e}");
        let e = Model::fit_detailed(&ex, &f, &c, 0, &options(Method::Local), &source, &DetailOptions { levels: 3, ..Default::default() }).err().unwrap();
        assert!(e.to_string().contains("levels"), "{e}");
    }

    /// The synthesis as it was before rig frames (predict, Poisson solve, LBS, then the
    /// detail layer's own `synthesize`), kept here as the reference of the rig-frame path.
    fn synthesize_detailed_old(m: &Model, c: &[Vec3], mode: DetailMode) -> (Vec<Vec3>, Vec<Vec3>) {
        let Predictor::Bones(rig) = &m.predictor else { unreachable!() };
        let (rotations, prior) = rig.predict(c, m.kp, m.method.pose_local());
        let translations = match &rig.stretch {
            Some(s) => rig.poisson.solve_stretched(&rotations, c, prior.as_deref(), s, &c.iter().flatten().copied().collect::<Vec<_>>()).unwrap(),
            None => rig.poisson.solve(&rotations, c, prior.as_deref(), None).unwrap(),
        };
        let ts: Vec<RigidTransform> = rotations.iter().zip(&translations).map(|(r, t)| RigidTransform { rotation: *r, translation: *t, scale: 1.0 }).collect();
        let base = rig.lbs.apply(&m.rest, &ts);
        let x: Vec<f64> = c.iter().flatten().copied().collect();
        let length = m.rest_length();
        let bone_x: Vec<f64> = ts.iter().flat_map(|t| bone_feature(&t.rotation, &t.translation, length)).collect();
        let (detailed, _) = m.details.as_ref().unwrap().synthesize(&base, mode, &x, Some(&bone_x)).unwrap();
        (base, detailed)
    }

    fn wrinkled_model(method: Method, levels: usize) -> (Model, Vec<Vec<Vec3>>, Vec<usize>) {
        let (ex, f, c) = training_set();
        let wrinkled: Vec<Vec<Vec3>> = ex
            .iter()
            .enumerate()
            .map(|(i, e)| e.iter().enumerate().map(|(v, q)| {
                let a = 0.01 * (1.0 + i as f64) * if (v / 4) % 2 == 0 { 1.0 } else { -1.0 };
                [q[0], q[1] * (1.0 + a), q[2] * (1.0 + a)]
            }).collect())
            .collect();
        let source = DetailSource::Smooth(crate::taubin_smoothing::TaubinOptions::default());
        let m = Model::fit_detailed(&wrinkled, &f, &c, 0, &options(method), &source, &DetailOptions { levels, ..Default::default() }).unwrap();
        (m, wrinkled, c)
    }

    #[test]
    fn synthesis_is_the_rig_frame_applied_bit_for_bit() {
        for method in [Method::GeometryStretch, Method::Local, Method::Global] {
            let (m, wrinkled, c) = wrinkled_model(method, 1);
            // Training poses and a pose between them.
            let mid: Vec<Vec3> = gather(&wrinkled[1], &c).iter().zip(gather(&wrinkled[2], &c)).map(|(a, b)| [0.5 * (a[0] + b[0]), 0.5 * (a[1] + b[1]), 0.5 * (a[2] + b[2])]).collect();
            for q in [gather(&wrinkled[0], &c), gather(&wrinkled[3], &c), mid] {
                for mode in DetailMode::ALL {
                    let (b_old, d_old) = synthesize_detailed_old(&m, &q, mode);
                    let (b, d) = m.synthesize_detailed(&q, mode).unwrap();
                    assert!(b == b_old && d == d_old, "{} {}", method.name(), mode.name());
                    let frame = m.rig_frame(&q, Some(mode)).unwrap();
                    assert_eq!(frame.detail.is_some(), mode != DetailMode::None);
                    assert_eq!(frame.pose_from_rest.len(), m.n_bones());
                    let (b2, d2) = m.apply_rig_frame_detailed(&frame).unwrap();
                    assert!(b2 == b_old && d2 == d_old, "{} {}", method.name(), mode.name());
                    assert!(m.skin(&frame).unwrap() == b_old && m.synthesize(&q).unwrap() == b_old);
                }
            }
        }
    }

    #[test]
    fn rig_frame_bad_input_is_an_error() {
        let (m, wrinkled, c) = wrinkled_model(Method::GeometryStretch, 0);
        let q = gather(&wrinkled[2], &c);
        assert!(matches!(m.rig_frame(&q[1..], None), Err(Error::ShapeMismatch { .. })));
        let mut nan = q.clone();
        nan[0][1] = f64::NAN;
        assert!(matches!(m.rig_frame(&nan, None), Err(Error::NonFinite { index: 0, .. })));
        let mut frame = m.rig_frame(&q, None).unwrap();
        frame.pose_from_rest.pop();
        assert!(matches!(m.skin(&frame), Err(Error::ShapeMismatch { .. })));
        let (ex, f, c) = training_set();
        let plain = Model::fit(&ex, &f, &c, 0, &options(Method::Local)).unwrap();
        let e = plain.rig_frame(&gather(&ex[1], &c), Some(DetailMode::Predicted)).err().unwrap();
        assert!(e.to_string().contains("no detail layer"), "{e}");
        assert!(plain.rig_frame(&gather(&ex[1], &c), None).is_ok());
        let ridge = Model::fit(&ex, &f, &c, 0, &options(Method::Ridge)).unwrap();
        let e = ridge.rig_frame(&gather(&ex[1], &c), None).err().unwrap();
        assert!(e.to_string().contains("ridge method has no bones"), "{e}");
    }

    #[test]
    fn blend_shapes_regroup_the_displacements() {
        let (m, wrinkled, c) = wrinkled_model(Method::GeometryStretch, 1);
        let layer = m.details().unwrap();
        let nf = layer.n_detailed();
        for mode in DetailMode::ALL {
            let q = gather(&wrinkled[3], &c);
            let frame = m.rig_frame(&q, Some(mode)).unwrap();
            let x: Vec<f64> = q.iter().flatten().copied().collect();
            let length = m.rest_length();
            let bone_x: Vec<f64> = frame.pose_from_rest.iter().flat_map(|t| bone_feature(&t.rotation, &t.translation, length)).collect();
            let h = layer.displacements(mode, &x, Some(&bone_x)).unwrap();
            let (mean, targets) = layer.blend_shape_basis(mode);
            let w = frame.detail.as_ref().map_or(vec![], |d| d.weights.clone());
            assert_eq!(targets.len(), w.len() * nf);
            let scale = h.iter().fold(0.0f64, |a, v| a.max(v.abs())).max(1e-300);
            for i in 0..nf {
                let g = mean[i] + w.iter().enumerate().map(|(f, wf)| wf * targets[f * nf + i]).sum::<f64>();
                assert!((g - h[i]).abs() <= 1e-12 * scale, "{} vertex {i}: {g} vs {}", mode.name(), h[i]);
            }
            // With identity bones the engine rig draws the synthesis of those bones: the same
            // displacements along the same normals, to the synthesis's `f32` buffer (within
            // 2^-25 of the bbox's side a position, plus the normals' rounding).
            let rig = m.blend_shape_rig(mode, None).unwrap();
            let still = RigFrame { pose_from_rest: vec![RigidTransform::identity(); m.n_bones()], detail: frame.detail.clone() };
            let engine = rig.pose(&still).unwrap();
            let (_, exact) = m.apply_rig_frame_detailed(&still).unwrap();
            let d = engine.iter().zip(&exact).map(|(a, b)| (0..3).map(|k| (a[k] - b[k]).abs()).fold(0.0, f64::max)).fold(0.0, f64::max);
            assert!(d < 1e-7 * length, "{}: {d} of {length}", mode.name());
            // The posed rig approximates the synthesis; both differ from the rest.
            let (_, truth) = m.apply_rig_frame_detailed(&frame).unwrap();
            let posed = rig.pose(&frame).unwrap();
            let e = crate::rms_error::rms_error(&posed, &truth, &rig.rest).unwrap();
            assert!(e < 0.02, "{}: engine rig vs synthesis {e}", mode.name());
            let wrong = RigFrame { detail: None, ..frame.clone() };
            assert_eq!(rig.pose(&wrong).is_err(), mode != DetailMode::None);
        }
    }
}
