//! Unit-quaternion helpers for regressing and blending bone rotations (§6.1.3, Eq. (3)).
//!
//! `q` and `−q` are the same rotation, so before quaternions are blended or fed to a
//! regressor they are put in one hemisphere (`q · ref ≥ 0`); otherwise an average of two
//! nearly equal rotations can cancel to nothing. The 4-vector layout used for regression
//! is `[w, x, y, z]` (scalar first).

use crate::{Error, Result};
use nalgebra::{Quaternion, UnitQuaternion};

/// `q` or `−q`, whichever lies in the hemisphere of `reference` (`result · reference ≥ 0`).
pub fn hemisphere_aligned(q: &UnitQuaternion<f64>, reference: &UnitQuaternion<f64>) -> UnitQuaternion<f64> {
    if q.coords.dot(&reference.coords) < 0.0 {
        UnitQuaternion::new_unchecked(-q.into_inner())
    } else {
        *q
    }
}

/// Normalised weighted blend `normalize(Σ_i w_i · align(q_i, q_0))` of `#Q` rotations.
///
/// Every quaternion is first aligned to the hemisphere of the one with the largest weight,
/// so flipping the sign of any input changes nothing. `weights`: #Q, non-negative, not all
/// zero (they need not sum to one). This is the quaternion form of Eq. (3).
pub fn blend(quaternions: &[UnitQuaternion<f64>], weights: &[f64]) -> Result<UnitQuaternion<f64>> {
    if quaternions.len() != weights.len() {
        return Err(Error::ShapeMismatch { what: "blend weights", expected: quaternions.len(), got: weights.len() });
    }
    if let Some(index) = weights.iter().position(|w| !w.is_finite()) {
        return Err(Error::NonFinite { what: "blend weight", index });
    }
    if let Some(i) = weights.iter().position(|&w| w < 0.0) {
        return Err(Error::InvalidInput(format!("blend weight {i} is negative ({})", weights[i])));
    }
    let Some(anchor) = (0..weights.len()).max_by(|&a, &b| weights[a].total_cmp(&weights[b]).then(b.cmp(&a))) else {
        return Err(Error::InvalidInput("blend needs at least one quaternion".into()));
    };
    if weights[anchor] <= 0.0 {
        return Err(Error::InvalidInput("blend weights are all zero".into()));
    }
    let reference = quaternions[anchor];
    let mut sum = Quaternion::new(0.0, 0.0, 0.0, 0.0);
    for (q, &w) in quaternions.iter().zip(weights) {
        sum += hemisphere_aligned(q, &reference).into_inner() * w;
    }
    // The aligned terms all have a non-negative dot with the anchor, whose own term is
    // strictly positive, so the sum cannot vanish.
    Ok(UnitQuaternion::from_quaternion(sum))
}

/// `[w, x, y, z]` of `q`, for use as a regression output.
pub fn to_vec4(q: &UnitQuaternion<f64>) -> [f64; 4] {
    [q.w, q.i, q.j, q.k]
}

/// The unit quaternion nearest to the 4-vector `[w, x, y, z]` (it is normalised), e.g. a
/// regressor's output. Errors when `v` is zero or not finite.
pub fn from_vec4(v: [f64; 4]) -> Result<UnitQuaternion<f64>> {
    if let Some(index) = v.iter().position(|x| !x.is_finite()) {
        return Err(Error::NonFinite { what: "quaternion component", index });
    }
    let q = Quaternion::new(v[0], v[1], v[2], v[3]);
    let norm = q.norm();
    if norm <= f64::MIN_POSITIVE {
        return Err(Error::Numerical("a zero 4-vector is no rotation".into()));
    }
    Ok(UnitQuaternion::new_unchecked(q / norm))
}

/// Relative rotation `q_rel = q_ref⁻¹ · q` (`ref_from_q` in frame terms), so that
/// `q = q_ref · q_rel`. Used to express a bone rotation relative to an example pose (§6.1.2).
pub fn relative_rotation(q_ref: &UnitQuaternion<f64>, q: &UnitQuaternion<f64>) -> UnitQuaternion<f64> {
    q_ref.inverse() * q
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    fn rot(axis: [f64; 3], angle: f64) -> UnitQuaternion<f64> {
        UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(Vector3::from(axis)), angle)
    }

    fn flipped(q: &UnitQuaternion<f64>) -> UnitQuaternion<f64> {
        UnitQuaternion::new_unchecked(-q.into_inner())
    }

    #[test]
    fn blend_of_identical_quaternions_is_that_quaternion() {
        let q = rot([1.0, 2.0, -0.5], 2.5);
        let b = blend(&[q, q, q], &[0.2, 0.5, 1.3]).unwrap();
        assert!(b.angle_to(&q) < 1e-12);
        // Also with sign-flipped copies.
        let b = blend(&[q, flipped(&q), q], &[0.2, 0.5, 1.3]).unwrap();
        assert!(b.angle_to(&q) < 1e-12);
    }

    #[test]
    fn sign_flips_of_inputs_change_nothing() {
        let qs = [rot([1.0, 0.0, 0.0], 0.3), rot([0.0, 1.0, 0.2], 1.1), rot([0.3, -1.0, 1.0], 2.9)];
        let w = [0.5, 0.3, 0.2];
        let b0 = blend(&qs, &w).unwrap();
        for mask in 1..8u32 {
            let qf: Vec<_> = qs.iter().enumerate().map(|(i, q)| if mask >> i & 1 == 1 { flipped(q) } else { *q }).collect();
            let b = blend(&qf, &w).unwrap();
            assert!(b.angle_to(&b0) < 1e-12, "mask {mask}");
        }
    }

    #[test]
    fn blend_halfway_between_two_rotations_about_one_axis() {
        let a = rot([0.0, 0.0, 1.0], 0.2);
        let b = rot([0.0, 0.0, 1.0], 1.0);
        let m = blend(&[a, flipped(&b)], &[1.0, 1.0]).unwrap();
        assert!(m.angle_to(&rot([0.0, 0.0, 1.0], 0.6)) < 1e-12);
    }

    #[test]
    fn bad_blend_input_is_an_error() {
        let q = UnitQuaternion::identity();
        assert!(matches!(blend(&[q], &[1.0, 2.0]), Err(Error::ShapeMismatch { .. })));
        assert!(blend(&[], &[]).is_err());
        assert!(blend(&[q, q], &[0.0, 0.0]).is_err());
        assert!(blend(&[q, q], &[1.0, -0.1]).is_err());
        assert!(matches!(blend(&[q], &[f64::NAN]), Err(Error::NonFinite { .. })));
    }

    #[test]
    fn vec4_round_trip_and_alignment() {
        let q = rot([0.2, 0.4, 0.9], -1.7);
        let back = from_vec4(to_vec4(&q)).unwrap();
        assert!((back.coords - q.coords).norm() < 1e-15);
        let scaled = to_vec4(&q).map(|x| 3.0 * x);
        assert!(from_vec4(scaled).unwrap().angle_to(&q) < 1e-12);
        assert!(from_vec4([0.0; 4]).is_err());
        let r = rot([1.0, 0.0, 0.0], 0.1);
        let f = hemisphere_aligned(&flipped(&q), &r);
        assert!(f.coords.dot(&r.coords) >= 0.0);
        assert!(f.angle_to(&q) < 1e-12);
    }

    #[test]
    fn relative_rotation_composes_back() {
        let a = rot([1.0, 1.0, 0.0], 0.7);
        let b = rot([0.0, 1.0, 1.0], -2.0);
        let rel = relative_rotation(&a, &b);
        assert!((a * rel).angle_to(&b) < 1e-12);
        assert!(relative_rotation(&a, &a).angle() < 1e-12);
    }
}
