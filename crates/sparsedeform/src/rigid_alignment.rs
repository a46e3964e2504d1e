//! Rigid (optionally similarity) alignment of corresponding point sets: Kabsch / Umeyama.
//!
//! The paper (§5) aligns each example to the reference from a few picked corresponding
//! points before anything else is learned; examples of one topology can use all vertices.

use crate::{Error, Result, Vec3};
use nalgebra::{Matrix3, Vector3};

/// `target ≈ scale · rotation · source + translation`: a transform named `target_from_source`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigidTransform {
    /// A proper rotation (det +1).
    pub rotation: Matrix3<f64>,
    pub translation: Vector3<f64>,
    /// 1 unless the alignment was asked to estimate a scale.
    pub scale: f64,
}

impl RigidTransform {
    pub fn identity() -> Self {
        Self { rotation: Matrix3::identity(), translation: Vector3::zeros(), scale: 1.0 }
    }

    /// Applies the transform to one point.
    pub fn apply(&self, q: Vec3) -> Vec3 {
        (self.scale * (self.rotation * Vector3::from(q)) + self.translation).into()
    }

    /// Applies the transform to every point.
    pub fn apply_all(&self, points: &[Vec3]) -> Vec<Vec3> {
        points.iter().map(|&q| self.apply(q)).collect()
    }
}

/// Options of [`rigid_alignment`].
#[derive(Debug, Clone, Default)]
pub struct AlignOptions<'a> {
    /// Align only these corresponding points (indices into both sets); all points if `None`.
    pub indices: Option<&'a [usize]>,
    /// Per-point weights (one per point of the full sets), all 1 if `None`.
    pub weights: Option<&'a [f64]>,
    /// Estimate a uniform scale too (Umeyama 1991); off by default.
    pub with_scale: bool,
}

/// The least-squares rigid transform `target_from_source` between corresponding points.
///
/// Minimises `Σ w_i |s·R·source_i + t − target_i|²` over rotations `R` (reflections
/// excluded), translations `t` and, with `with_scale`, `s > 0` (Kabsch 1976, Umeyama 1991).
/// Needs at least three non-collinear points of positive weight.
pub fn rigid_alignment(source: &[Vec3], target: &[Vec3], options: &AlignOptions) -> Result<RigidTransform> {
    if source.len() != target.len() {
        return Err(Error::ShapeMismatch { what: "corresponding point count", expected: source.len(), got: target.len() });
    }
    crate::mesh::validate_points("source point", source)?;
    crate::mesh::validate_points("target point", target)?;
    if let Some(w) = options.weights {
        if w.len() != source.len() {
            return Err(Error::ShapeMismatch { what: "weight count", expected: source.len(), got: w.len() });
        }
        if let Some(index) = w.iter().position(|x| !x.is_finite() || *x < 0.0) {
            return Err(Error::InvalidInput(format!("weight {index} must be finite and non-negative")));
        }
    }
    let all: Vec<usize>;
    let idx = match options.indices {
        Some(i) => {
            if let Some(&index) = i.iter().find(|&&k| k >= source.len()) {
                return Err(Error::IndexOutOfRange { what: "alignment point", index, len: source.len() });
            }
            i
        }
        None => {
            all = (0..source.len()).collect();
            &all
        }
    };
    let weight = |k: usize| options.weights.map_or(1.0, |w| w[k]);
    let total: f64 = idx.iter().map(|&k| weight(k)).sum();
    if idx.len() < 3 || total <= 0.0 {
        return Err(Error::InvalidInput(format!(
            "rigid alignment needs at least 3 weighted corresponding points, got {}",
            idx.len()
        )));
    }
    let mut cs = Vector3::zeros();
    let mut ct = Vector3::zeros();
    for &k in idx {
        cs += weight(k) * Vector3::from(source[k]);
        ct += weight(k) * Vector3::from(target[k]);
    }
    cs /= total;
    ct /= total;
    // Cross-covariance H = Σ w (t − ct)(s − cs)ᵀ, so that R = U·D·Vᵀ maximises tr(Rᵀ H).
    let mut h = Matrix3::zeros();
    let mut var_s = 0.0;
    for &k in idx {
        let ds = Vector3::from(source[k]) - cs;
        let dt = Vector3::from(target[k]) - ct;
        h += weight(k) * dt * ds.transpose();
        var_s += weight(k) * ds.norm_squared();
    }
    let svd = h.svd(true, true);
    let (u, v_t) = (svd.u.expect("requested U"), svd.v_t.expect("requested Vᵀ"));
    let sigma = svd.singular_values;
    // The second singular value vanishes for collinear points (σ sorted descending).
    if sigma[1] <= 1e-12 * sigma[0] || var_s == 0.0 {
        return Err(Error::InvalidInput(
            "rigid alignment points are collinear or coincident: the rotation is undetermined".into(),
        ));
    }
    let d = (u * v_t).determinant().signum();
    let dm = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d));
    let rotation = u * dm * v_t;
    let scale = if options.with_scale {
        // tr(Σ·D) / Σ w|s − cs|²; nalgebra sorts σ descending, so D flips the smallest.
        (sigma[0] + sigma[1] + d * sigma[2]) / var_s
    } else {
        1.0
    };
    let translation = ct - scale * (rotation * cs);
    Ok(RigidTransform { rotation, translation, scale })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, Unit};

    /// A deterministic pseudo-random cloud (xorshift) of `n` points.
    pub(crate) fn cloud(n: usize, seed: u64) -> Vec<Vec3> {
        let mut s = seed.wrapping_mul(0x9E3779B97F4A7C15) | 1;
        let mut next = move || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        (0..n).map(|_| [next(), next() * 2.0, next() * 0.5]).collect()
    }

    fn known_motion(scale: f64) -> RigidTransform {
        let axis = Unit::new_normalize(Vector3::new(0.3, -0.8, 0.5));
        RigidTransform {
            rotation: *Rotation3::from_axis_angle(&axis, 2.1).matrix(),
            translation: Vector3::new(1.5, -0.25, 3.0),
            scale,
        }
    }

    #[test]
    fn recovers_a_known_rigid_motion() {
        for (n, seed) in [(3, 1), (10, 2), (1000, 3)] {
            let src = cloud(n, seed);
            let truth = known_motion(1.0);
            let dst = truth.apply_all(&src);
            let got = rigid_alignment(&src, &dst, &AlignOptions::default()).unwrap();
            assert!((got.rotation - truth.rotation).abs().max() < 1e-9);
            assert!((got.translation - truth.translation).abs().max() < 1e-9);
            assert!((got.rotation.determinant() - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn recovers_scale_and_uses_only_the_given_points() {
        let src = cloud(50, 7);
        let truth = known_motion(0.37);
        let mut dst = truth.apply_all(&src);
        // Points outside the index set are garbage; the fit must ignore them.
        for q in dst.iter_mut().skip(10) {
            *q = [1e3, -1e3, 7.0];
        }
        let idx: Vec<usize> = (0..10).collect();
        let got = rigid_alignment(&src, &dst, &AlignOptions { indices: Some(&idx), with_scale: true, ..Default::default() }).unwrap();
        assert!((got.scale - 0.37).abs() < 1e-9);
        assert!((got.rotation - truth.rotation).abs().max() < 1e-9);
        assert!((got.translation - truth.translation).abs().max() < 1e-9);
    }

    #[test]
    fn never_returns_a_reflection() {
        let src = cloud(20, 11);
        let mirrored: Vec<Vec3> = src.iter().map(|q| [-q[0], q[1], q[2]]).collect();
        let got = rigid_alignment(&src, &mirrored, &AlignOptions::default()).unwrap();
        assert!((got.rotation.determinant() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn rejects_degenerate_input() {
        let line: Vec<Vec3> = (0..5).map(|i| [i as f64, 0.0, 0.0]).collect();
        assert!(rigid_alignment(&line, &line, &AlignOptions::default()).unwrap_err().to_string().contains("collinear"));
        let src = cloud(5, 1);
        assert!(matches!(rigid_alignment(&src, &src[..4], &AlignOptions::default()), Err(Error::ShapeMismatch { .. })));
        let idx = [0, 1, 9];
        assert!(matches!(
            rigid_alignment(&src, &src, &AlignOptions { indices: Some(&idx), ..Default::default() }),
            Err(Error::IndexOutOfRange { index: 9, .. })
        ));
        let mut nan = src.clone();
        nan[3][0] = f64::NAN;
        assert!(matches!(rigid_alignment(&src, &nan, &AlignOptions::default()), Err(Error::NonFinite { index: 3, .. })));
    }
}
