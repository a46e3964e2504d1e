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
/// (`x, y, z, 0`): its offset from the buffer's origin in units of its scale
/// ([`BufferFrame`]: the centre and size of the mesh's bounding box), so that `f32` keeps
/// 2^-24 of the mesh's size however large or small the mesh is and however far from the
/// coordinates' origin. Each point is one aligned 128-bit load, never split across cache
/// lines, at half the bytes of `f64`.
#[repr(C, align(16))]
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Point4f(pub [f32; 4]);

/// Where the points of a [`Point4f`] buffer are: point `q` stands for `origin + scale · q`.
/// `scale` is a power of two, so that scaling is exact: the buffer holds offsets of about
/// unit size whatever the mesh's size and place (no `f32` underflow or overflow in their
/// cross products), and each is within 2^-24 of the scale of its `f64` value.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BufferFrame {
    pub origin: Vec3,
    pub scale: f64,
}

impl BufferFrame {
    /// The points as they are (`origin` 0, `scale` 1): a plain `f64` buffer.
    pub const IDENTITY: BufferFrame = BufferFrame { origin: [0.0; 3], scale: 1.0 };

    /// The frame of `points`' bounding box ([`mesh::bounding_box`] by chunks in parallel,
    /// non-finite coordinates skipped): its centre, and
    /// the power of two nearest its largest side (1 where the box is empty or degenerate).
    /// Every detailed frame runs it.
    pub fn of_points(points: &[Vec3]) -> Self {
        use rayon::prelude::*;
        // Each chunk's box (`f64::min`/`max` skip NaN; infinities are dropped below), merged.
        let (lo, hi) = points.par_chunks(8192).map(mesh::bounding_box).reduce(
            || ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]),
            |(a, b), (c, d)| (std::array::from_fn(|k| a[k].min(c[k])), std::array::from_fn(|k| b[k].max(d[k]))),
        );
        let ok = |k: usize| lo[k] <= hi[k] && (hi[k] - lo[k]).is_finite();
        let origin = std::array::from_fn(|k| if ok(k) { 0.5 * lo[k] + 0.5 * hi[k] } else { 0.0 });
        let side = (0..3).filter(|&k| ok(k)).map(|k| hi[k] - lo[k]).fold(0.0, f64::max);
        let scale = if side > 0.0 && side.is_finite() {
            // 2^e with e = round(log2 side), built from its bits (exact), within the normal range.
            let e = (side.log2().round() as i64).clamp(-1000, 1000);
            f64::from_bits(((e + 1023) as u64) << 52)
        } else {
            1.0
        };
        BufferFrame { origin, scale }
    }
}

/// The point at `p` (three `f64`) as one register `x, y, z, 0`: a 128-bit load and a scalar
/// one, never reading past the point (the last point ends its buffer). The same lanes as
/// `_mm256_maskload_pd` with the mask `-1, -1, -1, 0`, which AMD's Zen cores run slowly: the
/// subdivision's rows took 1.7× as long with it.
///
/// # Safety
/// The running CPU must support AVX; `p .. p + 3` must be readable.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
#[inline]
pub(crate) unsafe fn load_xyz0(p: *const f64) -> std::arch::x86_64::__m256d {
    use std::arch::x86_64::*;
    // SAFETY: the caller's contract; `_mm_load_sd` zeroes the upper lane.
    unsafe { _mm256_insertf128_pd::<1>(_mm256_castpd128_pd256(_mm_loadu_pd(p)), _mm_load_sd(p.add(2))) }
}

/// The layouts of points that the per-frame gathers read ([`Vec3`], [`Point4f`]); sealed:
/// the vector passes load a padded point with an aligned 128-bit load, which only
/// [`Point4f`]'s alignment makes sound.
pub trait Position: sealed::Sealed + Copy + Send + Sync {
    /// Whether the point is [`Point4f`] (four `f32`, the fourth zero).
    const PADDED: bool;
    /// The coordinates, in the buffer's frame ([`BufferFrame`]).
    fn xyz(&self) -> Vec3;
    /// The point at `v`, in the buffer's frame (rounded to `f32` where padded).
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

#[cfg(test)]
mod tests {
    use super::*;

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn load_xyz0_reads_each_point_and_a_zero_lane_up_to_the_buffer_end() {
        if !std::arch::is_x86_feature_detected!("avx") {
            return;
        }
        // A boxed slice of exactly the points: the last point's load ends the allocation.
        let p: Box<[Vec3]> = (0..5).map(|i| [i as f64 + 0.5, -(i as f64) * 3.0, f64::from_bits(0x7ff8_0000_0000_0001 + i)]).collect();
        for (i, q) in p.iter().enumerate() {
            let mut lanes = [f64::NAN; 4];
            // SAFETY: AVX is present (checked above); point `i` is three readable f64.
            unsafe { std::arch::x86_64::_mm256_storeu_pd(lanes.as_mut_ptr(), load_xyz0(p.as_ptr().add(i) as *const f64)) };
            assert_eq!(lanes.map(f64::to_bits), [q[0], q[1], q[2], 0.0].map(f64::to_bits), "point {i}");
        }
    }

    #[test]
    fn buffer_frame_is_the_box_centre_and_a_power_of_two_near_its_side() {
        for n in [1usize, 2, 3, 12, 50] {
            for size in [1e-30, 1.0, 3.0, 1e30] {
                let mut p: Vec<Vec3> = (0..n).map(|i| [((i as f64 * 1.7).sin() * 3.0 + 100.0) * size, ((i as f64 * 0.3).cos() - 7.0) * size, i as f64 * 0.25 * size]).collect();
                let (lo, hi) = mesh::bounding_box(&p);
                let f = BufferFrame::of_points(&p);
                assert_eq!(f.origin, std::array::from_fn(|k| 0.5 * lo[k] + 0.5 * hi[k]), "{n} points of size {size}");
                let side = (0..3).map(|k| hi[k] - lo[k]).fold(0.0, f64::max);
                assert_eq!(f.scale.to_bits() & ((1u64 << 52) - 1), 0, "a power of two: {}", f.scale);
                if side > 0.0 {
                    assert!(f.scale >= side / 2f64.sqrt() * (1.0 - 1e-12) && f.scale <= side * 2f64.sqrt() * (1.0 + 1e-12), "scale {} for side {side}", f.scale);
                } else {
                    assert_eq!(f.scale, 1.0);
                }
                // A non-finite coordinate is skipped, never made the origin or the scale.
                p[n / 2] = [f64::NAN, f64::INFINITY, f64::NAN];
                let f = BufferFrame::of_points(&p);
                assert!(f.origin.iter().all(|x| x.is_finite()) && f.scale.is_finite() && f.scale > 0.0, "{f:?}");
            }
        }
        assert_eq!(BufferFrame::of_points(&[]), BufferFrame::IDENTITY);
    }
}
