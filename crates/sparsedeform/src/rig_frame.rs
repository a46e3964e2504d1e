//! One frame of a trained model as a skinned rig with blend shapes sees it: every bone's
//! `pose_from_rest` transform and the detail layer's per-frame blend-shape weights.
//!
//! [`crate::model::Model::rig_frame`] computes it from a control vector with the model's own
//! synthesis (§7: rotations by kernel CCA, Eq. 2–3; translations by the Poisson solve,
//! §6.1.3; detail weights by the per-vertex kernel CCA and the shrinkage, §6.2), and
//! `Model::synthesize` / `synthesize_detailed` are this frame applied (LBS of the rest,
//! Eq. 1, then Loop subdivision, normals and displacement, Eq. 4). The exporters (glTF,
//! USD) and GPU skinning take the same numbers, so they cannot drift from the synthesis.
//!
//! Detail as blend shapes: the displacement of detailed vertex `i` is
//! `h_i = mean_i + Σ_f w_f · target_f,i` ([`crate::detail_layer::DetailLayer::blend_shape_basis`]),
//! with `w` (#F) the `weights` of [`DetailWeights`]. Vertex baselines (`ridge`, `rbf`) have
//! no bones and hence no rig frame.

use crate::detail_layer::DetailMode;
use crate::rigid_alignment::RigidTransform;

/// One frame of the rig.
#[derive(Debug, Clone, PartialEq)]
pub struct RigFrame {
    /// Every bone's `pose_from_rest` transform, #B (proper rotation, translation, scale 1):
    /// a rest-pose point `x` skinned to bone `b` goes to `R_b x + t_b`.
    pub pose_from_rest: Vec<RigidTransform>,
    /// The detail layer's weights for this frame; None without details or for
    /// [`DetailMode::None`].
    pub detail: Option<DetailWeights>,
}

/// The detail layer's per-frame blend-shape weights.
#[derive(Debug, Clone, PartialEq)]
pub struct DetailWeights {
    /// The detail mode the weights belong to (its per-vertex gains are in the targets).
    pub mode: DetailMode,
    /// One weight per training example, #F (reference first), after the shrinkage.
    pub weights: Vec<f64>,
}
