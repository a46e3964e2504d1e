//! sparsedeform: detail-preserving controllable deformation from sparse examples.
//!
//! The core library of Huang et al., "Detail-Preserving Controllable Deformation from
//! Sparse Examples" (IEEE TVCG): geometry, registration, and (in later modules) the rig,
//! regression, Poisson solve and synthesis. Pure Rust: no UI, no Python, no file I/O
//! (the model, track and skeleton formats are parsed from bytes). Index letters used throughout: `V` vertices, `T` triangles,
//! `E` edges, `K` control points, `F` frames.
//!
//! Input checks are written `!(x > 0.0)` on purpose: the negated comparison is also true for
//! NaN, so one test rejects both, hence the clippy allowance.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod abstract_bones;
pub mod blend_shape_rig;
pub mod closest_point;
pub mod connected_pieces;
pub mod cuthill_mckee;
pub mod deformation_gradient;
pub mod deformation_graph;
pub mod detail_layer;
pub mod edge_stretch;
pub mod error;
pub mod farthest_point;
pub mod geodesic;
pub mod ik;
pub mod pose_prior;
pub mod intrinsic;
pub mod kcca;
pub mod laplacian;
pub mod laplacian_smoothing;
pub mod local_controls;
pub mod loop_subdivision;
pub mod mesh;
pub mod model;
pub mod model_format;
pub mod normal_displacement;
pub mod normals;
pub mod poisson_translation;
pub mod quaternion;
pub mod rbf;
pub mod regressor;
pub mod registration;
pub mod ridge;
pub mod rig_frame;
pub mod rigid_alignment;
pub mod rms_error;
pub mod scalar_kcca;
pub mod skeleton_format;
pub mod skinning_weights;
pub mod template_fitting;
pub mod track_format;
pub mod taubin_smoothing;

pub use error::{Error, Result};
pub use mesh::TriMesh;

/// A point or vector in 3D, in `f64`.
pub type Vec3 = [f64; 3];

/// A point of a per-frame buffer in `f32`, padded to 16 bytes and aligned to them
/// (`x, y, z, 0`): its offset from the buffer's origin (a point near the mesh, e.g. the
/// centre of the mesh's bounding box), so that `f32` keeps 2^-24 of the mesh's size
/// however far the mesh is from the coordinates' origin. Each point is one aligned 128-bit
/// load, never split across cache lines, at half the bytes of `f64`.
#[repr(C, align(16))]
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Point4f(pub [f32; 4]);

/// The layouts of points that the per-frame gathers read ([`Vec3`], [`Point4f`]); sealed:
/// the vector passes load a padded point with an aligned 128-bit load, which only
/// [`Point4f`]'s alignment makes sound.
pub trait Position: sealed::Sealed + Copy + Send + Sync {
    /// Whether the point is [`Point4f`] (four `f32`, the fourth zero).
    const PADDED: bool;
    /// The coordinates, relative to the buffer's origin.
    fn xyz(&self) -> Vec3;
    /// The point at `v`, relative to the buffer's origin (rounded to `f32` where padded).
    fn from_xyz(v: Vec3) -> Self;
}

impl Position for Vec3 {
    const PADDED: bool = false;
    #[inline]
    fn xyz(&self) -> Vec3 {
        *self
    }
    #[inline]
    fn from_xyz(v: Vec3) -> Self {
        v
    }
}

impl Position for Point4f {
    const PADDED: bool = true;
    #[inline]
    fn xyz(&self) -> Vec3 {
        [self.0[0] as f64, self.0[1] as f64, self.0[2] as f64]
    }
    #[inline]
    fn from_xyz(v: Vec3) -> Self {
        Point4f([v[0] as f32, v[1] as f32, v[2] as f32, 0.0])
    }
}

mod sealed {
    pub trait Sealed {}
    impl Sealed for super::Vec3 {}
    impl Sealed for super::Point4f {}
}
