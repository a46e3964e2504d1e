//! Registering one raw scan to the template (§5): rigid alignment from the picked markers
//! (Kabsch, scale optional, outlying markers trimmed), then non-rigid template fitting ([`crate::template_fitting`]).
//!
//! The result lives in the template's frame: the scan is moved by `template_from_scan`, so
//! registered examples of every scan share the template's position, and the moved scan is
//! the detail mesh that the fine-scale layer reads.

use crate::closest_point::ScanSurface;
use crate::rigid_alignment::{rigid_alignment, AlignOptions, RigidTransform};
use crate::template_fitting::{fit_template, FitOptions, Marker, TemplateFit};
use crate::{Error, Result, TriMesh};

/// Options of [`register_scan`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RegisterOptions {
    /// Estimate a uniform scale in the rigid alignment (a scan in other units); off by default.
    pub with_scale: bool,
    /// The non-rigid fitting.
    pub fit: FitOptions,
}

/// One registered scan.
#[derive(Debug, Clone, PartialEq)]
pub struct ScanRegistration {
    /// The rigid (or similarity) alignment of the scan onto the template, from the markers.
    pub template_from_scan: RigidTransform,
    /// The scan's vertices moved into the template's frame, #V_scan (its faces are unchanged).
    pub aligned_scan: Vec<crate::Vec3>,
    /// The fitted template (same topology as the template), in the template's frame.
    pub fit: TemplateFit,
}

/// Registers `scan` to `template` from `markers`, given as template vertex ↔ point on the scan
/// in the *scan's* frame (at least 3 distinct vertices, not collinear).
pub fn register_scan(template: &TriMesh, scan: &TriMesh, markers: &[Marker], options: &RegisterOptions) -> Result<ScanRegistration> {
    let n = template.n_vertices();
    if let Some(m) = markers.iter().find(|m| m.vertex >= n) {
        return Err(Error::IndexOutOfRange { what: "marker template vertex", index: m.vertex, len: n });
    }
    let on_scan: Vec<_> = markers.iter().map(|m| m.point).collect();
    let on_template: Vec<_> = markers.iter().map(|m| template.vertices()[m.vertex]).collect();
    let template_from_scan = trimmed_alignment(&on_scan, &on_template, options.with_scale)?;
    let aligned_scan = template_from_scan.apply_all(scan.vertices());
    let surface = ScanSurface::new(&scan.with_vertices(aligned_scan.clone())?)?;
    let moved: Vec<Marker> = markers.iter().map(|m| Marker { vertex: m.vertex, point: template_from_scan.apply(m.point) }).collect();
    let fit = fit_template(template, &surface, &moved, &options.fit)?;
    Ok(ScanRegistration { template_from_scan, aligned_scan, fit })
}

/// Kabsch over the markers, then again over those whose residual is at most 3× the median
/// (when at least 3 are left): one wrong marker must not tilt the whole scan, least of all a
/// scan whose surface cannot correct the tilt (a limb, a tube, a cylinder-like torso).
fn trimmed_alignment(on_scan: &[crate::Vec3], on_template: &[crate::Vec3], with_scale: bool) -> Result<RigidTransform> {
    let options = AlignOptions { with_scale, ..Default::default() };
    let first = rigid_alignment(on_scan, on_template, &options)?;
    let residual: Vec<f64> = on_scan
        .iter()
        .zip(on_template)
        .map(|(&q, &t)| {
            let a = first.apply(q);
            ((a[0] - t[0]).powi(2) + (a[1] - t[1]).powi(2) + (a[2] - t[2]).powi(2)).sqrt()
        })
        .collect();
    let mut sorted = residual.clone();
    sorted.sort_unstable_by(f64::total_cmp);
    let limit = 3.0 * sorted[sorted.len() / 2];
    let weights: Vec<f64> = residual.iter().map(|&r| if r <= limit { 1.0 } else { 0.0 }).collect();
    if weights.iter().sum::<f64>() < 3.0 || weights.iter().all(|&w| w == 1.0) {
        return Ok(first);
    }
    // Kept points may be collinear even if all were not: then the first fit stands.
    Ok(rigid_alignment(on_scan, on_template, &AlignOptions { weights: Some(&weights), ..options }).unwrap_or(first))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::template_fitting::tests::capsule;
    use nalgebra::{Rotation3, Unit, Vector3};

    #[test]
    fn recovers_a_known_rigid_motion() {
        let template = capsule(20, 16, 4.0, 0.5);
        let axis = Unit::new_normalize(Vector3::new(0.2, 0.9, -0.4));
        let motion = RigidTransform { rotation: *Rotation3::from_axis_angle(&axis, 1.3).matrix(), translation: Vector3::new(3.0, -1.0, 0.5), scale: 1.0 };
        // The scan: another tessellation of the same tube, moved.
        let fine = capsule(37, 24, 4.0, 0.5);
        let scan = fine.with_vertices(motion.apply_all(fine.vertices())).unwrap();
        let idx: Vec<usize> = (0..15).map(|k| k * template.n_vertices() / 15).collect();
        let markers: Vec<Marker> = idx.iter().map(|&i| Marker { vertex: i, point: motion.apply(template.vertices()[i]) }).collect();
        let r = register_scan(&template, &scan, &markers, &RegisterOptions::default()).unwrap();
        assert!((r.template_from_scan.rotation - motion.rotation.transpose()).abs().max() < 1e-9);
        let side = template.largest_side();
        let err = r.fit.vertices.iter().zip(template.vertices()).map(|(a, b)| (Vector3::from(*a) - Vector3::from(*b)).norm_squared()).sum::<f64>();
        let err = (err / template.n_vertices() as f64).sqrt() / side;
        // Only the tessellation differs: chords of a 24-gon against a 16-gon.
        assert!(err < 1.5e-3, "{err}");
        assert!(r.fit.rms_distance < 1e-3);
    }

    #[test]
    fn estimates_a_scale_only_when_asked() {
        let template = capsule(12, 10, 3.0, 0.5);
        let scan = template.with_vertices(template.vertices().iter().map(|q| [2.0 * q[0], 2.0 * q[1], 2.0 * q[2]]).collect()).unwrap();
        let markers: Vec<Marker> = [0, 17, 40, 77, 100].iter().map(|&i| Marker { vertex: i, point: scan.vertices()[i] }).collect();
        let r = register_scan(&template, &scan, &markers, &RegisterOptions { with_scale: true, ..Default::default() }).unwrap();
        assert!((r.template_from_scan.scale - 0.5).abs() < 1e-12);
        let err = r.fit.vertices.iter().zip(template.vertices()).map(|(a, b)| (Vector3::from(*a) - Vector3::from(*b)).norm()).fold(0.0, f64::max);
        assert!(err < 1e-9, "{err}");
        let r = register_scan(&template, &scan, &markers, &RegisterOptions::default()).unwrap();
        assert_eq!(r.template_from_scan.scale, 1.0);
        let bad = [Marker { vertex: 5000, point: [0.0; 3] }, markers[1], markers[2]];
        assert!(matches!(register_scan(&template, &scan, &bad, &RegisterOptions::default()), Err(Error::IndexOutOfRange { index: 5000, .. })));
    }
}
