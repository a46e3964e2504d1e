//! Registering one raw scan to the template (§5): rigid alignment from the picked markers
//! (Kabsch, scale optional, outlying markers trimmed), then non-rigid template fitting ([`crate::template_fitting`]).
//!
//! The result lives in the template's frame: the scan is moved by `template_from_scan`, so
//! registered examples of every scan share the template's position, and the moved scan is
//! the detail mesh that the fine-scale layer reads.

use crate::closest_point::ScanSurface;
use crate::local_controls::edge_path_distances;
use crate::rigid_alignment::{rigid_alignment, AlignOptions, RigidTransform};
use crate::template_fitting::{fit_template, FitOptions, Marker, TemplateFit};
use crate::{Error, Result, TriMesh};

/// Options of [`register_scan`].
#[derive(Debug, Clone, PartialEq)]
pub struct RegisterOptions {
    /// Estimate a uniform scale in the rigid alignment (a scan in other units); off by default.
    pub with_scale: bool,
    /// Drop a wrong marker before the fit by its geodesic neighbours, a test that
    /// articulation cannot fool: a surface that bends without stretching keeps every
    /// geodesic distance, so the straight distance between two correct markers on the scan
    /// is at most their geodesic distance on the template (along the edges). A marker is
    /// dropped when its distance to more than half of its (up to 6) geodesically nearest
    /// markers exceeds this many times their geodesic distance plus 5% of the template's
    /// largest side, worst first, at most a quarter of the markers, never below 6 (0: keep
    /// every marker). Default 2: on the shared horse, gallop and face sets (true poses; 40
    /// random and 60 k-means markers) no correct pair of neighbours goes beyond 1.5 times
    /// its geodesic distance plus 0.045 of the side.
    pub marker_stretch: f64,
    /// A second, older wrong-marker test, off by default (0): drop a marker whose leave-one-out prediction by a
    /// 3D thin-plate spline of the other markers' displacements misses it by more than this
    /// many times the median miss *and* by more than 5% of the template's largest side, worst
    /// first, at most a quarter of the markers, never below 6 (0: keep every marker). Default
    /// 0; 15 was the default before the geodesic test. On the simulated horse and face scans (60 markers, 17 poses) correct markers miss
    /// by at most 10.8× the median (0.16 of the bbox side), a marker thrown across the
    /// bounding box by 29–58× (0.45–0.89); on a tube bent by 90° (30 markers), 19×. Unlike [`FitOptions::marker_outlier`] (the same
    /// test through the mesh's own thin-plate energy) it does not see the surface, so an
    /// articulated limb's markers still predict one another.
    pub wrong_marker_factor: f64,
    /// The non-rigid fitting.
    pub fit: FitOptions,
}

impl Default for RegisterOptions {
    fn default() -> Self {
        Self { with_scale: false, marker_stretch: 2.0, wrong_marker_factor: 0.0, fit: FitOptions::default() }
    }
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
    if !(options.wrong_marker_factor >= 0.0 && options.wrong_marker_factor.is_finite()) {
        return Err(Error::InvalidInput(format!("the wrong-marker factor must be finite and non-negative, got {}", options.wrong_marker_factor)));
    }
    let on_scan: Vec<_> = markers.iter().map(|m| m.point).collect();
    let on_template: Vec<_> = markers.iter().map(|m| template.vertices()[m.vertex]).collect();
    let mut template_from_scan = trimmed_alignment(&on_scan, &on_template, options.with_scale)?;
    if !(options.marker_stretch >= 0.0 && options.marker_stretch.is_finite()) {
        return Err(Error::InvalidInput(format!("the marker stretch must be finite and non-negative, got {}", options.marker_stretch)));
    }
    let mut markers = markers.to_vec();
    let mut dropped = Vec::new();
    if options.marker_stretch > 0.0 && markers.len() > 6 {
        let moved: Vec<_> = markers.iter().map(|m| template_from_scan.apply(m.point)).collect();
        let vertices: Vec<usize> = markers.iter().map(|m| m.vertex).collect();
        let wrong = geodesically_inconsistent(template, &vertices, &moved, options.marker_stretch, 0.05 * template.largest_side(), markers.len() / 4)?;
        if !wrong.is_empty() {
            dropped.extend(wrong.iter().map(|&k| markers[k].vertex));
            let mut k = 0;
            markers.retain(|_| {
                k += 1;
                !wrong.contains(&(k - 1))
            });
            let on_scan: Vec<_> = markers.iter().map(|m| m.point).collect();
            let on_template: Vec<_> = markers.iter().map(|m| template.vertices()[m.vertex]).collect();
            template_from_scan = trimmed_alignment(&on_scan, &on_template, options.with_scale)?;
        }
    }
    if options.wrong_marker_factor > 0.0 {
        let floor = 0.05 * template.largest_side();
        let budget = on_scan.len() / 4;
        while markers.len() > 6 && dropped.len() < budget {
            let centres: Vec<_> = markers.iter().map(|m| template.vertices()[m.vertex]).collect();
            let moved: Vec<_> = markers.iter().map(|m| template_from_scan.apply(m.point)).collect();
            let Some(miss) = thin_plate_leave_one_out(&centres, &moved) else { break };
            let mut sorted = miss.clone();
            sorted.sort_unstable_by(f64::total_cmp);
            let limit = (options.wrong_marker_factor * sorted[sorted.len() / 2]).max(floor);
            let (worst, &d) = miss.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).expect("markers");
            if d <= limit {
                break;
            }
            dropped.push(markers.remove(worst).vertex);
            // The wrong marker may have tilted the alignment too.
            let on_scan: Vec<_> = markers.iter().map(|m| m.point).collect();
            let on_template: Vec<_> = markers.iter().map(|m| template.vertices()[m.vertex]).collect();
            template_from_scan = trimmed_alignment(&on_scan, &on_template, options.with_scale)?;
        }
    }
    let aligned_scan = template_from_scan.apply_all(scan.vertices());
    let surface = ScanSurface::new(&scan.with_vertices(aligned_scan.clone())?)?;
    let moved: Vec<Marker> = markers.iter().map(|m| Marker { vertex: m.vertex, point: template_from_scan.apply(m.point) }).collect();
    let mut fit = fit_template(template, &surface, &moved, &options.fit)?;
    dropped.append(&mut fit.rejected_markers);
    fit.rejected_markers = dropped;
    Ok(ScanRegistration { template_from_scan, aligned_scan, fit })
}

/// The markers (indices into `vertices`, #M template vertices whose points on the scan are
/// `points`, in the template's frame) to drop, worst first (see
/// [`RegisterOptions::marker_stretch`]): marker `k` *disagrees* with marker `j` when
/// `|z_k − z_j| > stretch · g_kj + floor`, `g_kj` their distance along the template's edges;
/// the marker disagreeing with the largest share of its (up to 6, still kept) geodesically
/// nearest markers goes while that share is above one half (ties: the larger summed excess),
/// at most `budget`, never leaving fewer than 6.
fn geodesically_inconsistent(template: &TriMesh, vertices: &[usize], points: &[crate::Vec3], stretch: f64, floor: f64, budget: usize) -> Result<Vec<usize>> {
    let m = vertices.len();
    let geo = edge_path_distances(template, vertices)?;
    let chord = |a: usize, b: usize| ((points[a][0] - points[b][0]).powi(2) + (points[a][1] - points[b][1]).powi(2) + (points[a][2] - points[b][2]).powi(2)).sqrt();
    let mut alive = vec![true; m];
    let mut out = Vec::new();
    while out.len() < budget && m - out.len() > 6 {
        let mut worst: Option<(f64, f64, usize)> = None;
        for k in 0..m {
            if !alive[k] {
                continue;
            }
            let mut near: Vec<(f64, usize)> = (0..m).filter(|&j| j != k && alive[j] && geo[k][vertices[j]].is_finite()).map(|j| (geo[k][vertices[j]], j)).collect();
            near.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            near.truncate(6);
            if near.is_empty() {
                continue;
            }
            let excess: Vec<f64> = near.iter().map(|&(g, j)| chord(k, j) - stretch * g - floor).collect();
            let share = excess.iter().filter(|&&e| e > 0.0).count() as f64 / near.len() as f64;
            let total: f64 = excess.iter().map(|e| e.max(0.0)).sum();
            if worst.is_none_or(|(s, t, _)| share > s || (share == s && total > t)) {
                worst = Some((share, total, k));
            }
        }
        match worst {
            Some((share, _, k)) if share > 0.5 => {
                alive[k] = false;
                out.push(k);
            }
            _ => break,
        }
    }
    Ok(out)
}

/// For markers at template points `centres` (#M) moved to `targets`, each marker's distance
/// from the prediction of a 3D thin-plate spline (`φ(r) = r`, the biharmonic kernel in 3D,
/// plus an affine part) interpolating the other markers' displacements, in closed form
/// (Rippa 1999: `e_k = c_k / (A⁻¹)_kk`, one inverse for all). `None` when the system is
/// singular or nearly so (markers on one plane or line, repeated markers).
fn thin_plate_leave_one_out(centres: &[crate::Vec3], targets: &[crate::Vec3]) -> Option<Vec<f64>> {
    use nalgebra::DMatrix;
    let n = centres.len();
    let dist = |a: &crate::Vec3, b: &crate::Vec3| ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt();
    let a = DMatrix::<f64>::from_fn(n + 4, n + 4, |i, j| match (i < n, j < n) {
        (true, true) => dist(&centres[i], &centres[j]),
        (true, false) => if j == n { 1.0 } else { centres[i][j - n - 1] },
        (false, true) => if i == n { 1.0 } else { centres[j][i - n - 1] },
        (false, false) => 0.0,
    });
    // Markers (nearly) on one plane leave the affine part undetermined: no test then.
    let affine = DMatrix::<f64>::from_fn(n, 4, |i, j| if j == 0 { 1.0 } else { centres[i][j - 1] - centres[0][j - 1] });
    let sv = affine.singular_values();
    if !(sv.min() > 1e-6 * sv.max()) {
        return None;
    }
    let inv = a.try_inverse()?;
    let rhs = DMatrix::<f64>::from_fn(n + 4, 3, |i, c| if i < n { targets[i][c] - centres[i][c] } else { 0.0 });
    let coef = &inv * rhs;
    let miss: Vec<f64> = (0..n)
        .map(|k| {
            let g = inv[(k, k)];
            (0..3).map(|c| (coef[(k, c)] / g).powi(2)).sum::<f64>().sqrt()
        })
        .collect();
    miss.iter().all(|x| x.is_finite()).then_some(miss)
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

    #[test]
    fn a_marker_thrown_across_the_scan_is_dropped_before_the_fit_and_only_it() {
        let template = capsule(20, 16, 4.0, 0.5);
        // The scan: the tube bent by a smooth, large displacement (a quarter turn of its end).
        let bend = |q: &crate::Vec3| -> crate::Vec3 {
            let a = 0.4 * q[2];
            [q[0] * a.cos() - q[1] * a.sin() + 0.1 * q[2] * q[2], q[0] * a.sin() + q[1] * a.cos(), q[2]]
        };
        let fine = capsule(37, 24, 4.0, 0.5);
        let scan = fine.with_vertices(fine.vertices().iter().map(bend).collect()).unwrap();
        let idx: Vec<usize> = (0..24).map(|k| k * template.n_vertices() / 24 + 3).collect();
        let mut markers: Vec<Marker> = idx.iter().map(|&i| Marker { vertex: i, point: bend(&template.vertices()[i]) }).collect();
        let clean = register_scan(&template, &scan, &markers, &RegisterOptions::default()).unwrap();
        assert!(clean.fit.rejected_markers.is_empty(), "{:?}", clean.fit.rejected_markers);
        let p = markers[9].point;
        markers[9].point = [-p[0] + 1.0, -p[1], 4.0 - p[2]];
        let r = register_scan(&template, &scan, &markers, &RegisterOptions::default()).unwrap();
        assert_eq!(r.fit.rejected_markers, vec![idx[9]]);
        let off = register_scan(&template, &scan, &markers, &RegisterOptions { marker_stretch: 0.0, ..Default::default() }).unwrap();
        // The older thin-plate test, on its own, catches it too.
        let tps = register_scan(&template, &scan, &markers, &RegisterOptions { marker_stretch: 0.0, wrong_marker_factor: 15.0, ..Default::default() }).unwrap();
        assert_eq!(tps.fit.rejected_markers, vec![idx[9]]);
        assert!(off.fit.rejected_markers.is_empty());
        let err = |v: &[crate::Vec3]| {
            let s: f64 = v.iter().zip(template.vertices()).map(|(a, b)| (Vector3::from(*a) - Vector3::from(bend(b))).norm_squared()).sum();
            (s / v.len() as f64).sqrt()
        };
        assert!(err(&r.fit.vertices) < 0.5 * err(&off.fit.vertices), "{} vs {}", err(&r.fit.vertices), err(&off.fit.vertices));
        assert!(matches!(
            register_scan(&template, &scan, &markers, &RegisterOptions { wrong_marker_factor: f64::NAN, ..Default::default() }),
            Err(Error::InvalidInput(_))
        ));
        assert!(register_scan(&template, &scan, &markers, &RegisterOptions { marker_stretch: -1.0, ..Default::default() }).unwrap_err().to_string().contains("marker stretch"));
    }

    #[test]
    fn the_geodesic_test_keeps_every_marker_of_a_folded_limb_and_catches_a_thrown_one() {
        // A tube bent into a U (180°, arc length kept): straight-line tests see the far
        // half's markers as wrong, geodesic distances barely change.
        let m = capsule(41, 12, 6.0, 0.4);
        let fold = |q: &crate::Vec3| -> crate::Vec3 { crate::template_fitting::tests::bend_capped(*q, 6.0, std::f64::consts::PI) };
        let idx: Vec<usize> = (0..20).map(|k| k * m.n_vertices() / 20 + 5).collect();
        let mut points: Vec<crate::Vec3> = idx.iter().map(|&i| fold(&m.vertices()[i])).collect();
        let side = m.largest_side();
        assert!(geodesically_inconsistent(&m, &idx, &points, 2.0, 0.05 * side, 5).unwrap().is_empty());
        points[7] = [points[7][0] + 0.0, points[7][1] + 4.0, points[7][2]];
        assert_eq!(geodesically_inconsistent(&m, &idx, &points, 2.0, 0.05 * side, 5).unwrap(), vec![7]);
    }

    #[test]
    fn the_leave_one_out_test_declines_coplanar_markers_and_is_exact_on_affine_motion() {
        let flat: Vec<crate::Vec3> = (0..20).map(|i| [(i % 5) as f64, (i / 5) as f64, 0.0]).collect();
        assert!(thin_plate_leave_one_out(&flat, &flat).is_none());
        let solid: Vec<crate::Vec3> = (0..20).map(|i| [(i % 5) as f64, (i / 5 % 2) as f64, (i / 10) as f64 + 0.1 * (i % 3) as f64]).collect();
        // An affine motion is reproduced exactly by the spline's affine part: every miss is 0.
        let moved: Vec<crate::Vec3> = solid.iter().map(|q| [1.1 * q[0] + 0.2 * q[1] + 3.0, q[1] - 0.3 * q[2], 0.9 * q[2] + 0.1 * q[0]]).collect();
        let miss = thin_plate_leave_one_out(&solid, &moved).unwrap();
        assert!(miss.iter().all(|&m| m < 1e-8), "{miss:?}");
    }
}
