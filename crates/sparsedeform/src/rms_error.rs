//! The error measure of the paper's Table 2.

use crate::mesh::bounding_box;
use crate::{Error, Result, Vec3};

/// RMS vertex distance between `predicted` and `truth` (#V each), in units of the largest
/// bounding-box side of `reference` (the paper's Table 2: "scale the reference's largest
/// bounding-box side to 1"). Both meshes must already be in the same (reference-aligned)
/// frame; rigid motions applied to both leave the value unchanged.
pub fn rms_error(predicted: &[Vec3], truth: &[Vec3], reference: &[Vec3]) -> Result<f64> {
    if predicted.len() != truth.len() {
        return Err(Error::ShapeMismatch { what: "vertex count of the prediction", expected: truth.len(), got: predicted.len() });
    }
    if truth.is_empty() {
        return Err(Error::InvalidInput("the error of an empty mesh is undefined".into()));
    }
    let (lo, hi) = bounding_box(reference);
    let side = (0..3).map(|k| hi[k] - lo[k]).fold(0.0, f64::max);
    if !(side > 0.0 && side.is_finite()) {
        return Err(Error::InvalidInput("the reference mesh has no extent: its largest bounding-box side is zero".into()));
    }
    let sum: f64 = predicted
        .iter()
        .zip(truth)
        .map(|(a, b)| (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>())
        .sum();
    let rms = (sum / truth.len() as f64).sqrt() / side;
    if rms.is_finite() { Ok(rms) } else { Err(Error::NonFinite { what: "error value", index: 0 }) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reference_value() {
        // Reference spans 2 on its largest side; every vertex is off by 0.1 ⇒ 0.05.
        let reference = vec![[0.0, 0.0, 0.0], [2.0, 1.0, 0.5]];
        let truth = vec![[1.0, 0.0, 0.0], [0.0, 3.0, 0.0]];
        let predicted = vec![[1.1, 0.0, 0.0], [0.0, 3.0, -0.1]];
        assert!((rms_error(&predicted, &truth, &reference).unwrap() - 0.05).abs() < 1e-15);
        assert_eq!(rms_error(&truth, &truth, &reference).unwrap(), 0.0);
        assert!(rms_error(&truth, &truth[..1], &reference).is_err());
        assert!(rms_error(&truth, &truth, &[[1.0; 3]]).is_err());
    }
}
