//! Non-rigid template fitting (§5): deform a template mesh onto a scan of another topology so
//! that every template vertex lands on the corresponding surface point.
//!
//! # Method: a deformation graph, a thin-plate marker stage, then ARAP non-rigid ICP
//! The unknowns are the template's new positions `x` (`#V × 3`); `p` is the template, `L`
//! its Laplacian with cotangent weights `w_ij` (clamped positive, normalised to a mean vertex
//! sum of 1), `z_k` the marker points of the template vertices `v_k`. The neighbours `N(i)`
//! and weights are those of the template's intrinsic Delaunay triangulation
//! (`intrinsic_weights`, [`crate::intrinsic`]): the same edges where the mesh is Delaunay, a
//! flipped diagonal (rest vector: the chord) where it is not. Its interior cotangent weights
//! are never negative, so a strip of obtuse slivers (a face's closed lips) neither carries huge
//! weights nor has its long edges clamped out of the energy (60 k-means markers: face-poses
//! 0.0187 → 0.0145, horse-poses 0.0067 → 0.0064; docs/registration-results.md).
//!
//! 0. **Large rotations, coarse** (`graph_nodes`, 200 by default): an embedded deformation
//!    graph ([`crate::deformation_graph`], per-node rotations) solved from the markers, then
//!    fitted to the scan's closest points with the markers held (coarse ICP, rejection as
//!    below). A limb that turns by 90° turns as a chain of rigid nodes: the linear thin-plate
//!    stage alone shears it, and a limb without a marker is carried along rigidly instead of
//!    being left behind (40 random markers on the horse poses: the worst pose 0.077 → 0.015).
//!    Where the markers are dense the graph's node-level rotations are coarser than the
//!    linear stage's own (60 k-means markers on the horse poses: 8% worse), so it is kept
//!    per scan only when it is the better start: both the linear thin-plate start and the
//!    thin-plate about the markers' graph interpolate the markers, and the one whose surface
//!    lies closer to the scan (RMS closest-point distance over all vertices) wins; a sheared
//!    or left-behind limb lies off the scan.
//! 1. **Markers** (`marker_iterations` solves of one factorisation): the thin-plate energy
//!    `|Lx − Rδ|² + m Σ_k |x_{v_k} − z_k|²`, `δ = Lp` the rest Laplacian coordinates turned by
//!    the per-vertex rotations `R_i` of the previous solve (of the graph stage's result in the
//!    first; none without it), `m` the
//!    marker weight. Second order, so point markers pull whole limbs: with a membrane
//!    energy (ARAP, or Amberg's first-order stiffness) a point constraint is ill-posed — the
//!    Laplacian's Green's function is logarithmic — and pulls a spike while the rest follows
//!    the markers' mean (we measured exactly that: the horse stayed at its rigid error).
//! 2. **Closest points** (per stiffness `s` of the schedule, up to `iterations` solves):
//!
//!    ```text
//!    E(x) = s Σ_i Σ_{j∈N(i)} w_ij |(x_i − x_j) − R_i e_ij|²            (ARAP stiffness)
//!         + Σ_i d_i |x_i − y_i|²_π                                     (closest points)
//!         + m s Σ_k |x_{v_k} − z_k|²                                   (markers)
//!    ```
//!
//!    with `R_i` the polar rotations of the local edge covariances of the previous iterate
//!    (Sorkine & Alexa 2007), `y_i` the closest scan point (a BVH, [`ScanSurface`]), `d_i` the
//!    vertex's lumped area over its mean for an accepted match and 0 for a rejected one, and
//!    `|·|²_π` a blend of point-to-point and point-to-plane (`point_to_plane`, by default all
//!    point-to-plane, so that the stiffness alone sets the tangential layout). The rest edges
//!    `e_ij` are the template's `p_i − p_j` far from the markers and, near them, the marker
//!    stage's own edges turned back by its rotation at `i` (`start_shape`: there the start
//!    carries the stretch the markers measured). The normal equations
//!    `(2sL + D + msK) x = s Σ_j w_ij (R_i e_ij − R_j e_ji) + D y + ms z` are one #V × #V
//!    sparse Cholesky (faer, symbolic step once) with three right-hand sides, or one
//!    3V × 3V system with a point-to-plane share.
//!
//! 3. **Turned limbs** (`limb_search`, ours): a segment without a marker that the stages
//!    above carried straight on (a hoof, a folded lower leg) lies off the scan, where no
//!    closest point is accepted to pull it round. Each such region (vertices farther than
//!    `max(0.02 · side, 2 mean edges)` from the scan) is turned about candidate joints (the
//!    border of the region grown by 0–16 rings) by sampled rotations, scored against the part
//!    of the scan that no fitted vertex explains, and the best refined as a rigid motion by
//!    a few ICP steps against that part; when the best turn halves its distance, four
//!    of its vertices that the turn puts on that part, turned, become extra markers and
//!    stages 0–2 run again. The refit is
//!    kept when it lies closer to the scan. On the horse sets with 40 random markers this
//!    brings the poses whose hooves had no marker from 23–25% of their motion to under 15%
//!    (docs/registration-results.md).
//!
//! The stiffness falls over the schedule (Amberg, Romdhani & Vetter 2007, "Optimal step
//! nonrigid ICP"), and the marker pull with it, so the fit ends on the surface and imprecise
//! or wrong markers lose their grip. A match is rejected when it lies on the scan's boundary
//! or a non-manifold edge (a hole: the true correspondence is missing), when the scan's
//! normal there differs from the deformed template's by more than `max_normal_angle`, or when
//! it is farther than `distance_rejection` times the median match distance; a rejected vertex
//! is carried by its neighbours' stiffness, so a defect stays local.
//!
//! # Why this and not Amberg's affine stiffness or deformation transfer
//! Amberg's per-vertex affine transforms (12 unknowns a vertex, a 4V × 4V system refactorised
//! every iteration) penalise only *differences* of neighbouring affine maps: a smoothly
//! varying stretch or shear along the surface costs almost nothing, so vertices slide
//! tangentially and the correspondence (not the surface) is off; the correspondence step
//! of Sumner & Popović 2004 has the same freedom through its deformation-gradient
//! smoothness. Scans of one subject in different poses are close to isometric, and the ARAP
//! term keeps every template edge its rest length and orientation up to a rotation unless
//! the data insist, which is what pins the tangential position; rotations are per vertex, so
//! large articulations are followed. Its system is V × V with three right-hand sides, 16×
//! fewer unknowns than Amberg's: an 8K-vertex fit takes seconds on 2 cores.

use crate::closest_point::{MeshDefects, ScanSurface, SurfaceHit};
use crate::deformation_graph::{DeformationGraph, GraphPose, Target};
use crate::laplacian::lumped_mass;
use crate::mesh::p;
use crate::normals::{vertex_normals_of, NormalWeighting};
use crate::rigid_alignment::{rigid_alignment, AlignOptions};
use crate::{Error, Result, TriMesh, Vec3};
use faer::linalg::solvers::SolveCore;
use faer::sparse::linalg::solvers::{Llt, SymbolicLlt};
use faer::sparse::{SparseColMat, Triplet};
use faer::{Conj, Mat, Side};
use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;

/// A picked correspondence: template vertex `vertex` belongs at `point` (in the scan's frame
/// as the fitting sees it, i.e. after rigid alignment).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Marker {
    pub vertex: usize,
    pub point: Vec3,
}

/// Options of [`fit_template`]; [`FitOptions::default`] gives the values below.
#[derive(Debug, Clone, PartialEq)]
pub struct FitOptions {
    /// The stiffness schedule `s`, non-increasing (a repeated value runs more iterations at
    /// it): the ARAP weight relative to the closest-point term. Default `[10, 10, 10, 3, 3, 3,
    /// 1, 1, 1, 0.3, 0.1, 0.03]`: the stiff levels converged (three times `iterations` each),
    /// so that marker-free parts turn and the layout relaxes, then the soft ones to end on the
    /// surface (docs/registration-results.md).
    pub stiffness: Vec<f64>,
    /// `m`: the weight of one marker relative to the stiffness (so markers fade with `s`).
    /// Default 30.
    pub marker_weight: f64,
    /// A marker holds the vertices within this many edges of its vertex as a rigid patch
    /// (0: the vertex alone). Default 0.
    pub marker_rings: usize,
    /// Iterations of the marker-only thin-plate stage (from the rest pose the first without
    /// rotations; about the graph's start, with its rotations). Default 2.
    pub marker_iterations: usize,
    /// Nodes of the embedded deformation graph ([`crate::deformation_graph`]) of the
    /// large-rotation stage: the graph is solved from the markers; when the thin-plate start
    /// about it lies closer to the scan than the linear thin-plate start (module docs), it is
    /// fitted to the scan's closest points (coarse ICP) and the fit goes on from there,
    /// otherwise from the linear start ([`TemplateFit::graph_used`] says which; a graph
    /// stage that fails loses the comparison). With `marker_iterations` 0 there is no
    /// linear start and the graph is always used. 0: always
    /// the linear start (the method before issue 16). Capped at #V. Default 200
    /// (docs/registration-results.md).
    pub graph_nodes: usize,
    /// The coarse ICP's data weights `γ` (per node, relative to one graph edge), one level
    /// each, up to `iterations` closest-point updates a level; empty: the graph follows the
    /// markers only. Default `[0.3, 1, 3]`.
    pub graph_data: Vec<f64>,
    /// Iterations per stiffness level at most. Default 8.
    pub iterations: usize,
    /// A level ends early once no vertex moved by more than this many mean template edge
    /// lengths. Default 0.01.
    pub tolerance: f64,
    /// Matches whose scan normal is farther than this from the deformed template's vertex
    /// normal are rejected, in degrees. Default 60.
    pub max_normal_angle: f64,
    /// Matches farther than this times the median match distance (and farther than one mean
    /// template edge length) are rejected. Default 4.
    pub distance_rejection: f64,
    /// Reject matches that land on a boundary edge or vertex of the scan. Default true.
    pub reject_boundary: bool,
    /// Drop a marker whose leave-one-out thin-plate prediction from the other markers misses
    /// it by more than this many times the median miss and two mean edge lengths, worst
    /// first, at most a quarter of them, never below 6 (0: keep every marker). Needs
    /// `marker_rings == 0`. Default 0 (off): with sparse markers on strongly articulated
    /// poses the *correct* markers' misses reach 17–30× the median (simulated horse and face
    /// scans), so only a grossly wrong marker on a mildly deformed scan is told apart; 5
    /// suits scans close to the template.
    pub marker_outlier: f64,
    /// `π ∈ [0, 1]`: the share of the closest-point term measured along the scan's normal
    /// (point-to-plane), the rest point-to-point. A point-to-point pull resists sliding along
    /// the surface, so layout errors of the marker stage stay; point-to-plane leaves the
    /// tangential layout to the stiffness (about the start's shape near the markers,
    /// `start_shape`). Above 0 the solve is 3V × 3V, about twice the time per iteration.
    /// Default 1.
    pub point_to_plane: f64,
    /// Near the markers the ICP's stiffness keeps the local shape of the marker stage's
    /// result (each edge of the start turned back by the start's rotation at its vertex)
    /// instead of the template's: there the start carries the stretch the markers measured
    /// (a face's expression). The share falls with the edge-path distance `g` to the nearest
    /// marker as `exp(−(g/h)²)`, `h` the markers' median spacing, so that far from every
    /// marker, where the start is an extrapolation, the template's shape holds
    /// (docs/registration-results.md). Default true; false: the template's edges everywhere
    /// (the method before).
    pub start_shape: bool,
    /// The stiffness's edges and cotangent weights come from the template's intrinsic
    /// Delaunay triangulation ([`crate::intrinsic`], ours): every interior weight is then
    /// non-negative, and a strip of long sliver triangles (a face's closed lips) neither
    /// dominates the energy with huge cotangents nor drops out of it with negative ones
    /// clamped. A flipped edge's rest vector is the chord between its two vertices. Default
    /// true; false: the mesh's own edges and cotangent weights (the method before).
    pub intrinsic_weights: bool,
    /// Turned limbs (ours): after the fit, a connected region of the template that lies off
    /// the scan (every vertex farther than `max(0.02 · side, 2 mean edges)` from it, at least
    /// 0.5% and at most a quarter of the vertices) is a segment without a marker that the fit
    /// left behind or turned the wrong way; the ICP cannot turn it back from there. Its
    /// rotations about candidate joints (the centroids of the borders of the region grown by
    /// 0, 2, 4, 8 and 16 rings) are searched up to this many degrees, in 10° steps about 400
    /// axes, then refined by 4° and 2° steps and by rigid ICP steps (the joint then free;
    /// the turn kept within this range), against the part of the scan that no fitted vertex
    /// explains; when one puts it at most half as far from that part as it is, four of its
    /// vertices that it puts on that part (within half a mean edge), turned, become extra
    /// markers and the fit runs again. The second fit is kept
    /// when it lies closer to the scan ([`TemplateFit::limbs_turned`],
    /// [`TemplateFit::limbs_tried`]). 0: off. Default 120.
    pub limb_search: f64,
}

impl Default for FitOptions {
    fn default() -> Self {
        Self {
            stiffness: vec![10.0, 10.0, 10.0, 3.0, 3.0, 3.0, 1.0, 1.0, 1.0, 0.3, 0.1, 0.03],
            marker_weight: 30.0,
            marker_rings: 0,
            marker_iterations: 2,
            graph_nodes: 200,
            graph_data: vec![0.3, 1.0, 3.0],
            iterations: 8,
            tolerance: 0.01,
            max_normal_angle: 60.0,
            distance_rejection: 4.0,
            reject_boundary: true,
            point_to_plane: 1.0,
            start_shape: true,
            intrinsic_weights: true,
            marker_outlier: 0.0,
            limb_search: 120.0,
        }
    }
}

/// The result of [`fit_template`].
#[derive(Debug, Clone, PartialEq)]
pub struct TemplateFit {
    /// The fitted template, #V, in the scan's frame.
    pub vertices: Vec<Vec3>,
    /// Distance of each fitted vertex to the scan surface, #V.
    pub distances: Vec<f64>,
    /// Whether each vertex's final match was accepted (not on a hole, normal-compatible,
    /// not an outlier), #V.
    pub matched: Vec<bool>,
    /// RMS distance to the scan over the accepted matches, in units of the template's largest
    /// bounding-box side (the fitting error).
    pub rms_distance: f64,
    /// RMS distance of the marker vertices from their marker points, same unit.
    pub marker_rms: f64,
    /// Total solver iterations (the kept start's marker stage included; the start that lost
    /// the comparison of [`FitOptions::graph_nodes`] is not counted).
    pub iterations: usize,
    /// Template vertices of the markers dropped as wrong (see `marker_outlier`), in the
    /// order they were dropped; `marker_rms` is over the kept ones.
    pub rejected_markers: Vec<usize>,
    /// Whether the fit started from the deformation graph's stage (see
    /// [`FitOptions::graph_nodes`]); false: from the linear thin-plate marker stage.
    pub graph_used: bool,
    /// Off-scan regions turned by [`FitOptions::limb_search`] in the kept fit (0: the first
    /// fit was kept).
    pub limbs_turned: usize,
    /// Off-scan regions the limb search turned and refitted, whether the refit was kept or
    /// not: `limbs_tried > limbs_turned` means a second fit ran and was dropped (it costs
    /// about one fit's time).
    pub limbs_tried: usize,
}

/// Fits `template` (#V) onto `scan` guided by `markers` (≥ 3, distinct vertices); see the
/// module docs. The template must be edge-manifold without zero-area triangles.
pub fn fit_template(template: &TriMesh, scan: &ScanSurface, markers: &[Marker], options: &FitOptions) -> Result<TemplateFit> {
    validate(template, markers, options)?;
    let fit = fit_once(template, scan, markers, options)?;
    if options.limb_search == 0.0 {
        return Ok(fit);
    }
    let turned = turned_limbs(template, scan, &fit, markers, options.limb_search);
    if turned.is_empty() {
        return Ok(fit);
    }
    // The user's markers the first fit kept, and the turned regions' vertices.
    let kept: Vec<Marker> = markers.iter().filter(|m| !fit.rejected_markers.contains(&m.vertex)).copied().collect();
    let mut all = kept.clone();
    all.extend(turned.iter().flatten());
    let tried = turned.len();
    let Ok(mut refit) = fit_once(template, scan, &all, options) else { return Ok(TemplateFit { limbs_tried: tried, ..fit }) };
    if scan_rms(scan, &refit.vertices) >= scan_rms(scan, &fit.vertices) {
        return Ok(TemplateFit { limbs_tried: tried, ..fit });
    }
    // Reported over the user's markers only.
    let side = template.largest_side();
    let kept: Vec<&Marker> = kept.iter().filter(|m| !refit.rejected_markers.contains(&m.vertex)).collect();
    refit.marker_rms = marker_rms(&refit.vertices, &kept, side);
    let user: Vec<usize> = markers.iter().map(|m| m.vertex).collect();
    let mut rejected = fit.rejected_markers.clone();
    rejected.extend(refit.rejected_markers.iter().filter(|v| user.contains(v)));
    refit.rejected_markers = rejected;
    refit.iterations += fit.iterations;
    refit.limbs_turned = tried;
    refit.limbs_tried = tried;
    Ok(refit)
}

/// One fit: the marker stage (and the graph's start), then the ICP; the module docs.
fn fit_once(template: &TriMesh, scan: &ScanSurface, markers: &[Marker], options: &FitOptions) -> Result<TemplateFit> {
    let n = template.n_vertices();
    let rest = template.vertices();
    let faces = template.faces();
    let (nbr_offsets, nbr, weight) = arap_weights(template, options.intrinsic_weights);
    let mass = lumped_mass(template);
    let mean_mass = mass.iter().sum::<f64>() / n as f64;
    let mean_edge = template.mean_edge_length();
    let side = template.largest_side();

    // Two stiffness operators, each with its own pattern and symbolic Cholesky: L² (2-ring)
    // for the marker stage, L (1-ring, far less fill) for the ICP stages; the diagonal
    // changes with the matches.
    // L² is built only when a stage needs it (the thin-plate marker stage or its outlier test).
    let need_lap2 = options.marker_iterations > 0 || (options.marker_outlier > 0.0 && options.marker_rings == 0);
    let mut trip = Vec::with_capacity(n * 64);
    for j in (0..n).filter(|_| need_lap2) {
        let row = nbr_offsets[j]..nbr_offsets[j + 1];
        let mut col: Vec<(usize, f64)> = row.clone().map(|k| (nbr[k], -weight[k])).collect();
        col.push((j, row.map(|k| weight[k]).sum()));
        for &(i, a) in &col {
            for &(k, b) in &col {
                trip.push(Triplet::new(i, k, a * b));
            }
        }
    }
    let lap2 = SparseColMat::try_new_from_triplets(n, n, &trip).map_err(|e| Error::Numerical(format!("fitting matrix assembly: {e:?}")))?;
    trip.clear();
    for j in 0..n {
        let mut d = 0.0;
        for k in nbr_offsets[j]..nbr_offsets[j + 1] {
            trip.push(Triplet::new(nbr[k], j, -weight[k]));
            d += weight[k];
        }
        trip.push(Triplet::new(j, j, d));
    }
    let lap1 = SparseColMat::try_new_from_triplets(n, n, &trip).map_err(|e| Error::Numerical(format!("fitting matrix assembly: {e:?}")))?;
    drop(trip);
    let op2 = if need_lap2 { Some(Operator::new(lap2)?) } else { None };
    let op1 = Operator::new(lap1)?;
    let lap2 = || op2.as_ref().expect("L² is built for the stages that use it");
    let lap1 = &op1;
    let delta: Vec<Vector3<f64>> = (0..n)
        .map(|i| (nbr_offsets[i]..nbr_offsets[i + 1]).map(|k| weight[k] * (p(rest, i) - p(rest, nbr[k]))).sum())
        .collect();
    // Wrong markers: each marker's leave-one-out thin-plate prediction from the others,
    // `(x_k − w g_k z_k) / (1 − w g_k)` with `g_k = (A⁻¹)_kk` (Sherman–Morrison on the one
    // factorisation); a marker whose prediction misses it by more than `marker_outlier`
    // times the median miss is dropped, so it cannot drag a large region.
    let mut rejected_markers = Vec::new();
    let mut kept: Vec<Marker> = markers.to_vec();
    if options.marker_outlier > 0.0 && options.marker_rings == 0 {
        let w = options.marker_weight;
        let mut lap_delta = Mat::<f64>::zeros(n, 3);
        for i in 0..n {
            let b: Vector3<f64> = (nbr_offsets[i]..nbr_offsets[i + 1]).map(|k| weight[k] * (delta[i] - delta[nbr[k]])).sum();
            for c in 0..3 {
                lap_delta[(i, c)] = b[c];
            }
        }
        // Worst first, one at a time: a wrong marker also spoils its neighbours' predictions.
        while kept.len() > 6 && rejected_markers.len() < markers.len() / 4 {
            let mut diag = vec![0.0; n];
            for m in &kept {
                diag[m.vertex] += w;
            }
            let llt = lap2().factor(1.0, &diag)?;
            let mut rhs = lap_delta.clone();
            for m in &kept {
                for c in 0..3 {
                    rhs[(m.vertex, c)] += w * m.point[c];
                }
            }
            llt.solve_in_place_with_conj(Conj::No, rhs.as_mut());
            let miss: Vec<f64> = kept
                .iter()
                .map(|m| {
                    let mut e = Mat::<f64>::zeros(n, 1);
                    e[(m.vertex, 0)] = 1.0;
                    llt.solve_in_place_with_conj(Conj::No, e.as_mut());
                    let g = e[(m.vertex, 0)];
                    let denom = 1.0 - w * g;
                    (0..3).map(|c| ((rhs[(m.vertex, c)] - w * g * m.point[c]) / denom - m.point[c]).powi(2)).sum::<f64>().sqrt()
                })
                .collect();
            let mut sorted = miss.clone();
            sorted.sort_unstable_by(f64::total_cmp);
            let limit = (options.marker_outlier * sorted[sorted.len() / 2]).max(2.0 * mean_edge);
            let (worst, &d) = miss.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).expect("markers");
            if d <= limit {
                break;
            }
            rejected_markers.push(kept.remove(worst).vertex);
        }
    }
    let markers = kept;
    let markers = &markers[..];
    let patches = marker_patches(template, markers, options.marker_rings);
    let add_markers = |rhs: &mut Mat<f64>, rot: Option<&[Matrix3<f64>]>, marker_w: f64| {
        for &(k, j, w) in &patches {
            let m = &markers[k];
            let offset = p(rest, j) - p(rest, m.vertex);
            let target = Vector3::from(m.point) + rot.map_or(offset, |r| r[m.vertex] * offset);
            for c in 0..3 {
                rhs[(j, c)] += marker_w * w * target[c];
            }
        }
    };
    let to_points = |rhs: &Mat<f64>| -> Vec<Vec3> { (0..n).map(|i| [rhs[(i, 0)], rhs[(i, 1)], rhs[(i, 2)]]).collect() };
    let max_move = |a: &[Vec3], b: &[Vec3]| a.iter().zip(b).map(|(u, v)| (Vector3::from(*u) - Vector3::from(*v)).norm()).fold(0.0, f64::max);

    let mut iterations = 0;
    // Stage 1: a thin-plate (L²) interpolation of the marker displacements, well-posed for
    // point constraints, with the rest Laplacian coordinates δ = Lp turned by the per-vertex
    // rotations of the previous iterate (of `start` in the first, none without one).
    let thin_plate_llt = if options.marker_iterations > 0 {
        let mut diag = vec![0.0; n];
        for &(_, j, w) in &patches {
            diag[j] += options.marker_weight * w;
        }
        Some(lap2().factor(1.0, &diag)?)
    } else {
        None
    };
    let thin_plate = |start: Option<&[Vec3]>, iterations: &mut usize| -> Result<Vec<Vec3>> {
        let llt = thin_plate_llt.as_ref().expect("factorised when marker_iterations > 0");
        let mut x: Vec<Vec3> = start.map_or_else(|| rest.to_vec(), <[Vec3]>::to_vec);
        for it in 0..options.marker_iterations {
            let rot = (it > 0 || start.is_some()).then(|| rotations(rest, &x, &nbr_offsets, &nbr, &weight));
            let rd: Vec<Vector3<f64>> = (0..n).map(|i| rot.as_ref().map_or(delta[i], |r| r[i] * delta[i])).collect();
            let mut rhs = Mat::<f64>::zeros(n, 3);
            for i in 0..n {
                let mut b = Vector3::zeros();
                for k in nbr_offsets[i]..nbr_offsets[i + 1] {
                    b += weight[k] * (rd[i] - rd[nbr[k]]);
                }
                for c in 0..3 {
                    rhs[(i, c)] = b[c];
                }
            }
            add_markers(&mut rhs, rot.as_deref(), options.marker_weight);
            llt.solve_in_place_with_conj(Conj::No, rhs.as_mut());
            let next = to_points(&rhs);
            *iterations += 1;
            let moved = max_move(&next, &x);
            x = next;
            if moved < options.tolerance * mean_edge {
                break;
            }
        }
        check_finite(&x)?;
        Ok(x)
    };
    let mut graph_used = false;
    let x = if options.graph_nodes > 0 && options.marker_iterations > 0 {
        // The linear start first: a graph stage that fails (a diverging solve, a singular
        // system) loses the comparison instead of failing a fit that does not need it.
        // `iterations` counts the kept start's steps only.
        let mut linear_steps = 0;
        let linear = thin_plate(None, &mut linear_steps)?;
        let graph = GraphStage::new(template, markers, options).and_then(|stage| {
            let start = graph_start(&stage);
            let mut steps = 0;
            let about_graph = thin_plate(Some(&start), &mut steps)?;
            Ok((stage, about_graph, steps))
        });
        match graph {
            // Two starts that both interpolate the markers: the linear thin-plate from the
            // rest pose, and the thin-plate about the rotations of the graph solved from the
            // markers. Where the markers are dense both are close and the linear one is
            // finer (the graph's rotations are node-level); where a segment has no marker
            // the linear one shears it or leaves it behind, off the scan, while the graph
            // carries it rigidly. The scan tells them apart: the start whose surface lies
            // closer to it (RMS closest-point distance over every vertex) is kept; a tie
            // (both on the scan to rounding) keeps the linear one.
            Ok((mut stage, about_graph, steps)) if scan_rms(scan, &about_graph) < scan_rms(scan, &linear) - 1e-9 * side => {
                graph_used = true;
                iterations += stage.steps + steps;
                iterations += stage.fit_to_scan(scan, faces, options, &mass, mean_mass, mean_edge)?;
                thin_plate(Some(&graph_start(&stage)), &mut iterations)?
            }
            _ => {
                iterations += linear_steps;
                linear
            }
        }
    } else if options.graph_nodes > 0 {
        // no marker stage: the graph alone
        let mut stage = GraphStage::new(template, markers, options)?;
        graph_used = true;
        iterations += stage.steps;
        iterations += stage.fit_to_scan(scan, faces, options, &mass, mean_mass, mean_edge)?;
        graph_start(&stage)
    } else if options.marker_iterations > 0 {
        thin_plate(None, &mut iterations)?
    } else {
        rest.to_vec()
    };
    let mut x = x;
    check_finite(&x)?;

    // The ICP stages: ARAP stiffness (2sL), closest points, markers fading with s. With a
    // point-to-plane share the coordinates couple: a 3V × 3V system, (3i + c) ordering.
    let cos_max = options.max_normal_angle.to_radians().cos();
    // The stiffness's rest edge of every ordered pair (i → nbr[k]): near the markers the
    // start's edge turned back by the start's rotation at i, far from them the template's,
    // blended by `marker_trust` (`start_shape`); or the template's everywhere.
    let rest_edges: Vec<Vector3<f64>> = {
        let pairs = || (0..n).flat_map(|i| (nbr_offsets[i]..nbr_offsets[i + 1]).map(move |k| (i, k)));
        if options.start_shape {
            let r0 = rotations(rest, &x, &nbr_offsets, &nbr, &weight);
            let trust = marker_trust(template, markers)?;
            pairs()
                .map(|(i, k)| {
                    let (j, a) = (nbr[k], trust[i]);
                    (1.0 - a) * (p(rest, i) - p(rest, j)) + a * (r0[i].transpose() * (p(&x, i) - p(&x, j)))
                })
                .collect()
        } else {
            pairs().map(|(i, k)| p(rest, i) - p(rest, nbr[k])).collect()
        }
    };
    let reverse: Vec<usize> = (0..n)
        .flat_map(|i| (nbr_offsets[i]..nbr_offsets[i + 1]).map(move |k| (i, k)))
        .map(|(i, k)| {
            let j = nbr[k];
            (nbr_offsets[j]..nbr_offsets[j + 1]).find(|&q| nbr[q] == i).expect("symmetric neighbours")
        })
        .collect();
    let mut matches = closest(scan, &x, faces, options, cos_max, mean_edge);
    let plane = options.point_to_plane;
    let mut symbolic3: Option<SymbolicLlt<usize>> = None;
    for &s in &options.stiffness {
        let mw = options.marker_weight * s;
        for _ in 0..options.iterations {
            let data: Vec<f64> = (0..n).map(|i| if matches.accepted[i] { mass[i] / mean_mass } else { 0.0 }).collect();
            let mut marker_diag = vec![0.0; n];
            for &(_, j, w) in &patches {
                marker_diag[j] += mw * w;
            }
            let rot = edge_rotations(&rest_edges, &x, &nbr_offsets, &nbr, &weight);
            // Per vertex the 3 × 3 data block D_i = d_i ((1 − π) I + π n nᵀ) and its target D_i y_i.
            let block = |i: usize| -> Matrix3<f64> {
                let nn = Vector3::from(matches.normals[i]);
                data[i] * ((1.0 - plane) * Matrix3::identity() + plane * nn * nn.transpose())
            };
            let mut rhs = Mat::<f64>::zeros(n, 3);
            for i in 0..n {
                let mut b = Vector3::zeros();
                for k in nbr_offsets[i]..nbr_offsets[i + 1] {
                    let j = nbr[k];
                    b += weight[k] * (rot[i] * rest_edges[k] - rot[j] * rest_edges[reverse[k]]);
                }
                b = s * b + block(i) * Vector3::from(matches.points[i]);
                for c in 0..3 {
                    rhs[(i, c)] = b[c];
                }
            }
            add_markers(&mut rhs, Some(&rot), mw);
            let next = if plane == 0.0 {
                let diag: Vec<f64> = (0..n).map(|i| data[i] + marker_diag[i]).collect();
                let llt = lap1.factor(2.0 * s, &diag)?;
                llt.solve_in_place_with_conj(Conj::No, rhs.as_mut());
                to_points(&rhs)
            } else {
                let mut trip = Vec::with_capacity(3 * nbr.len() + 9 * n);
                for i in 0..n {
                    let mut d = 0.0;
                    for k in nbr_offsets[i]..nbr_offsets[i + 1] {
                        for c in 0..3 {
                            trip.push(Triplet::new(3 * nbr[k] + c, 3 * i + c, -2.0 * s * weight[k]));
                        }
                        d += weight[k];
                    }
                    let blk = block(i) + Matrix3::identity() * (2.0 * s * d + marker_diag[i]);
                    for r in 0..3 {
                        for c in 0..3 {
                            trip.push(Triplet::new(3 * i + r, 3 * i + c, blk[(r, c)]));
                        }
                    }
                }
                let a = SparseColMat::try_new_from_triplets(3 * n, 3 * n, &trip).map_err(|e| Error::Numerical(format!("fitting matrix assembly: {e:?}")))?;
                if symbolic3.is_none() {
                    symbolic3 = Some(SymbolicLlt::try_new(a.symbolic(), Side::Lower).map_err(|e| Error::Numerical(format!("symbolic Cholesky of the fitting matrix: {e:?}")))?);
                }
                let llt = Llt::try_new_with_symbolic(symbolic3.clone().expect("set above"), a.as_ref(), Side::Lower)
                    .map_err(|e| Error::Numerical(format!("Cholesky of the fitting matrix: {e:?}")))?;
                let mut flat = Mat::<f64>::from_fn(3 * n, 1, |r, _| rhs[(r / 3, r % 3)]);
                llt.solve_in_place_with_conj(Conj::No, flat.as_mut());
                (0..n).map(|i| [flat[(3 * i, 0)], flat[(3 * i + 1, 0)], flat[(3 * i + 2, 0)]]).collect()
            };
            iterations += 1;
            let moved = max_move(&next, &x);
            x = next;
            check_finite(&x)?;
            matches = closest(scan, &x, faces, options, cos_max, mean_edge);
            if moved < options.tolerance * mean_edge {
                break;
            }
        }
    }

    let (mut sum, mut count) = (0.0, 0usize);
    for i in 0..n {
        if matches.accepted[i] {
            sum += matches.distances[i].powi(2);
            count += 1;
        }
    }
    let rms_distance = if count > 0 { (sum / count as f64).sqrt() / side } else { f64::INFINITY };
    let marker_rms = marker_rms(&x, &markers.iter().collect::<Vec<_>>(), side);
    Ok(TemplateFit { vertices: x, distances: matches.distances, matched: matches.accepted, rms_distance, marker_rms, iterations, rejected_markers, graph_used, limbs_turned: 0, limbs_tried: 0 })
}

/// The extra markers of [`FitOptions::limb_search`] for `fit`, four a turned region (none
/// when no region qualifies or a step cannot be built: the first fit then stands).
fn turned_limbs(template: &TriMesh, scan: &ScanSurface, fit: &TemplateFit, markers: &[Marker], max_degrees: f64) -> Vec<Vec<Marker>> {
    let n = template.n_vertices();
    let side = template.largest_side();
    let mean_edge = template.mean_edge_length();
    let tau = (0.02 * side).max(2.0 * mean_edge);
    let x = &fit.vertices;
    let adj = template.vertex_neighbours();
    let mut marked = vec![false; n];
    for m in markers {
        marked[m.vertex] = true;
    }
    let regions = off_scan_regions(&adj, &fit.distances, tau);
    let (lo, hi) = ((n / 200).max(10), n / 4);
    let candidates: Vec<usize> = (0..regions.len()).filter(|&c| (lo..=hi).contains(&regions[c].len())).collect();
    if candidates.is_empty() {
        return Vec::new();
    }
    // The part of the scan no fitted vertex explains: its triangles with a vertex farther
    // than `tau` from the fitted surface.
    let Ok(fitted) = TriMesh::new(x.to_vec(), template.faces().to_vec()).and_then(|m| ScanSurface::new(&m)) else { return Vec::new() };
    let sv = scan.mesh().vertices();
    let far: Vec<bool> = sv.par_iter().with_min_len(256).map(|&q| fitted.closest_point(q).distance > tau).collect();
    let mut index = vec![usize::MAX; sv.len()];
    let (mut uv, mut uf) = (Vec::new(), Vec::new());
    for t in scan.mesh().faces().iter().filter(|t| t.iter().any(|&v| far[v])) {
        uf.push(t.map(|v| {
            if index[v] == usize::MAX {
                index[v] = uv.len();
                uv.push(sv[v]);
            }
            index[v]
        }));
    }
    if uf.is_empty() {
        return Vec::new();
    }
    let Ok(target) = TriMesh::new(uv, uf).and_then(|m| ScanSurface::new(&m)) else { return Vec::new() };
    let rotations = rotation_samples(max_degrees);
    let cap = 0.1 * side;
    let mut out = Vec::new();
    for c in candidates {
        let r = &regions[c];
        // The joint lies where the region meets the fitted part, or further up the limb
        // when the fit bent it partway: pivots at the border of the region grown by 0, 2,
        // 4, 8 and 16 rings of edges (a quarter of the template at most).
        let mut grown = vec![false; n];
        for &i in r {
            grown[i] = true;
        }
        let (mut front, mut size, mut rings) = (r.clone(), r.len(), 0);
        let mut pivots = Vec::new();
        for target_rings in [0, 2, 4, 8, 16] {
            while rings < target_rings && size <= hi {
                let mut next = Vec::new();
                for &i in &front {
                    for &j in &adj[i] {
                        if !grown[j] {
                            grown[j] = true;
                            next.push(j);
                        }
                    }
                }
                size += next.len();
                front = next;
                rings += 1;
            }
            if size > hi || front.is_empty() {
                break;
            }
            // The border: the vertices just outside the grown region.
            let mut border: Vec<usize> = front.iter().flat_map(|&i| adj[i].iter().copied()).filter(|&j| !grown[j]).collect();
            border.sort_unstable();
            border.dedup();
            if border.is_empty() {
                break;
            }
            pivots.push(border.iter().map(|&j| p(x, j)).sum::<Vector3<f64>>() / border.len() as f64);
        }
        let offsets = |pivot: &Vector3<f64>, count: usize| -> Vec<Vector3<f64>> { (0..count.min(r.len())).map(|k| p(x, r[k * r.len() / count.min(r.len())]) - pivot).collect() };
        let score = |pivot: &Vector3<f64>, rot: &Matrix3<f64>, q: &[Vector3<f64>]| -> f64 {
            let s: f64 = q.iter().map(|d| target.closest_point((pivot + rot * d).into()).distance.min(cap).powi(2)).sum();
            (s / q.len() as f64).sqrt()
        };
        let Some(first) = pivots.first() else { continue };
        let identity = score(first, &Matrix3::identity(), &offsets(first, 1000));
        // Per pivot, coarse over every rotation with 100 of the region's vertices, then the
        // 8 best again with up to 1,000; the best pair over the pivots.
        let mut best: Option<(f64, usize, usize)> = None;
        for (pi, pivot) in pivots.iter().enumerate() {
            let coarse = offsets(pivot, 100);
            let mut scored: Vec<(f64, usize)> = rotations.par_iter().enumerate().skip(1).map(|(k, rot)| (score(pivot, rot, &coarse), k)).collect();
            scored.sort_unstable_by(|a, b| a.0.total_cmp(&b.0));
            let fine = offsets(pivot, 1000);
            for &(_, k) in scored.iter().take(8) {
                let e = score(pivot, &rotations[k], &fine);
                if best.is_none_or(|b| e < b.0) {
                    best = Some((e, k, pi));
                }
            }
        }
        let Some((mut e, k, pi)) = best else { continue };
        let pivot = pivots[pi];
        // Refined about the best sample: small turns of 4° and then 2° about 50 axes.
        let mut rot = rotations[k];
        let fine = offsets(&pivot, 1000);
        for step in [4.0, 2.0] {
            let small = small_rotations(step);
            if let Some((es, r2)) = small.par_iter().map(|d| d * rot).map(|r2| (score(&pivot, &r2, &fine), r2)).min_by(|a, b| a.0.total_cmp(&b.0)) {
                if es < e {
                    (e, rot) = (es, r2);
                }
            }
        }
        // Then as a free rigid motion: point-to-point ICP steps of the turned region against
        // the unexplained scan (matches nearer than `cap`), kept while the score falls and
        // the turn stays within `max_degrees`; this frees the pivot the samples fixed and the
        // 2° grid.
        let mut shift = pivot - rot * pivot;
        let src: Vec<Vector3<f64>> = fine.iter().map(|d| pivot + d).collect();
        // The region moved by (rot, shift) and its closest points on the target: one query
        // each, serving both the score of a step and the next step's matches.
        let place = |rot: &Matrix3<f64>, shift: &Vector3<f64>| -> (Vec<Vec3>, Vec<SurfaceHit>) {
            let y: Vec<Vec3> = src.iter().map(|q| (rot * q + shift).into()).collect();
            let hits = y.par_iter().map(|&q| target.closest_point(q)).collect();
            (y, hits)
        };
        let (mut y, mut hits) = place(&rot, &shift);
        for _ in 0..10 {
            let w: Vec<f64> = hits.iter().map(|h| if h.distance < cap { 1.0 } else { 0.0 }).collect();
            let c: Vec<Vec3> = hits.iter().map(|h| h.point).collect();
            let Ok(step) = rigid_alignment(&y, &c, &AlignOptions { weights: Some(&w), ..AlignOptions::default() }) else { break };
            let (r2, t2) = (step.rotation * rot, step.rotation * shift + step.translation);
            // The search's range bounds the refined turn too.
            if nalgebra::Rotation3::from_matrix_unchecked(r2).angle().to_degrees() > max_degrees {
                break;
            }
            let (y2, hits2) = place(&r2, &t2);
            let es = (hits2.iter().map(|h| h.distance.min(cap).powi(2)).sum::<f64>() / hits2.len() as f64).sqrt();
            if es >= e {
                break;
            }
            (e, rot, shift, y, hits) = (es, r2, t2, y2, hits2);
        }
        if e > 0.5 * identity {
            continue;
        }
        // Four of its vertices: the farthest from the joint, then farthest-point picks among
        // those at least 0.3 of that far (away from the joint, where the turn shows most).
        // Only vertices that the turn puts on the unexplained scan (within half a mean edge of
        // it) qualify: a marker off the scan (a tube's cap apex, sunk by the first fit and
        // carried along by the turn) would hold its vertex there through the second fit.
        let on_scan: Vec<bool> = r.par_iter().map(|&i| target.closest_point((rot * p(x, i) + shift).into()).distance <= 0.5 * mean_edge).collect();
        let reach: Vec<f64> = r.iter().map(|&i| (p(x, i) - pivot).norm()).collect();
        let top = reach.iter().cloned().fold(0.0, f64::max);
        let turned = |i: usize| rot * p(x, r[i]) + shift;
        let Some(first) = (0..r.len()).filter(|&i| on_scan[i]).max_by(|&a, &b| reach[a].total_cmp(&reach[b])) else {
            continue;
        };
        let mut pick = vec![first];
        while pick.len() < 4.min(r.len()) {
            let next = (0..r.len())
                .filter(|&i| on_scan[i] && reach[i] >= 0.3 * top && !pick.contains(&i))
                .map(|i| (pick.iter().map(|&j| (turned(i) - turned(j)).norm()).fold(f64::INFINITY, f64::min), i))
                .max_by(|a, b| a.0.total_cmp(&b.0));
            match next {
                Some((_, i)) => pick.push(i),
                None => break,
            }
        }
        let extra: Vec<Marker> = pick.into_iter().filter(|&i| !marked[r[i]]).map(|i| Marker { vertex: r[i], point: turned(i).into() }).collect();
        if !extra.is_empty() {
            out.push(extra);
        }
    }
    out
}

/// Connected regions (over `adj`) of the vertices farther than `tau` from the scan.
fn off_scan_regions(adj: &[Vec<usize>], distances: &[f64], tau: f64) -> Vec<Vec<usize>> {
    let mut taken = vec![false; distances.len()];
    let mut regions = Vec::new();
    for s in 0..distances.len() {
        if distances[s] <= tau || taken[s] {
            continue;
        }
        taken[s] = true;
        let mut r = vec![s];
        let mut k = 0;
        while k < r.len() {
            for &j in &adj[r[k]] {
                if distances[j] > tau && !taken[j] {
                    taken[j] = true;
                    r.push(j);
                }
            }
            k += 1;
        }
        regions.push(r);
    }
    regions
}

/// The identity, then rotations about 400 evenly spread axes ([`fibonacci_axes`]) by 10°,
/// 20°, … up to `max_degrees`.
fn rotation_samples(max_degrees: f64) -> Vec<Matrix3<f64>> {
    let mut out = vec![Matrix3::identity()];
    for axis in fibonacci_axes(400) {
        let mut a = 10.0;
        while a <= max_degrees + 1e-9 {
            out.push(*nalgebra::Rotation3::from_axis_angle(&axis, a.to_radians()).matrix());
            a += 10.0;
        }
    }
    out
}

/// Turns by `degrees` about 50 evenly spread axes.
fn small_rotations(degrees: f64) -> Vec<Matrix3<f64>> {
    fibonacci_axes(50).map(|axis| *nalgebra::Rotation3::from_axis_angle(&axis, degrees.to_radians()).matrix()).collect()
}

/// `n` unit axes evenly spread over the sphere (a Fibonacci sphere).
fn fibonacci_axes(n: usize) -> impl Iterator<Item = nalgebra::Unit<Vector3<f64>>> {
    (0..n).map(move |i| {
        let z = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
        let t = std::f64::consts::PI * (1.0 + 5f64.sqrt()) * (i as f64 + 0.5);
        let r = (1.0 - z * z).max(0.0).sqrt();
        nalgebra::Unit::new_normalize(Vector3::new(r * t.cos(), r * t.sin(), z))
    })
}

/// RMS distance of the marker vertices of `x` from their points, over `side`.
fn marker_rms(x: &[Vec3], markers: &[&Marker], side: f64) -> f64 {
    let sq: f64 = markers.iter().map(|m| (p(x, m.vertex) - Vector3::from(m.point)).norm_squared()).sum();
    (sq / markers.len().max(1) as f64).sqrt() / side
}

/// RMS distance of `x` (#V) to the scan surface, over every vertex.
fn scan_rms(scan: &ScanSurface, x: &[Vec3]) -> f64 {
    let sq: f64 = x.par_iter().with_min_len(256).map(|&q| scan.closest_point(q).distance.powi(2)).sum();
    (sq / x.len() as f64).sqrt()
}

fn graph_start(stage: &GraphStage) -> Vec<Vec3> {
    stage.graph.apply(&stage.pose)
}

/// The large-rotation stage: an embedded deformation graph solved from the markers (weight
/// `marker_weight` against one graph edge, [`GraphStage::new`]), then fitted to the scan's
/// closest points with the markers held ([`GraphStage::fit_to_scan`]).
struct GraphStage {
    graph: DeformationGraph,
    pose: GraphPose,
    marker_targets: Vec<Target>,
    /// Local/global steps of the marker solve.
    steps: usize,
}

impl GraphStage {
    fn new(template: &TriMesh, markers: &[Marker], options: &FitOptions) -> Result<Self> {
        let graph = DeformationGraph::new(template, options.graph_nodes.min(template.n_vertices()))?;
        let mut pose = GraphPose::identity(graph.n_nodes());
        let marker_targets: Vec<Target> = markers.iter().map(|m| Target { vertex: m.vertex, point: m.point, weight: options.marker_weight }).collect();
        let steps = graph.solve(&mut pose, &marker_targets, 300, 1e-4)?;
        Ok(Self { graph, pose, marker_targets, steps })
    }

    /// The coarse ICP: per vertex a data weight `γ · #N / #V` times its lumped area over the
    /// mean, so the data pull on one node is about `γ`; `γ` rising over `graph_data`, up to
    /// `iterations` closest-point updates each, three local/global steps per update, the
    /// matches rejected as in the per-vertex ICP. Returns the steps taken.
    fn fit_to_scan(&mut self, scan: &ScanSurface, faces: &[[usize; 3]], options: &FitOptions, mass: &[f64], mean_mass: f64, mean_edge: f64) -> Result<usize> {
        let n = mass.len();
        let mut x = self.graph.apply(&self.pose);
        let cos_max = options.max_normal_angle.to_radians().cos();
        let per_node = self.graph.n_nodes() as f64 / n as f64;
        let mut steps = 0;
        for &gamma in &options.graph_data {
            for _ in 0..options.iterations {
                let matches = closest(scan, &x, faces, options, cos_max, mean_edge);
                let mut targets = self.marker_targets.clone();
                targets.extend((0..n).filter(|&i| matches.accepted[i]).map(|i| Target { vertex: i, point: matches.points[i], weight: gamma * per_node * mass[i] / mean_mass }));
                steps += self.graph.solve(&mut self.pose, &targets, 3, 0.0)?;
                let next = self.graph.apply(&self.pose);
                let moved = next.iter().zip(x.iter()).map(|(u, v)| (Vector3::from(*u) - Vector3::from(*v)).norm()).fold(0.0, f64::max);
                x = next;
                if moved < options.tolerance * mean_edge {
                    break;
                }
            }
        }
        Ok(steps)
    }
}

/// A sparse symmetric operator with its symbolic Cholesky and the positions of its
/// diagonal in the value array: `scale · op + diag(d)` is factorised numerically only.
struct Operator {
    matrix: SparseColMat<usize, f64>,
    symbolic: SymbolicLlt<usize>,
    diag_pos: Vec<usize>,
}

impl Operator {
    fn new(matrix: SparseColMat<usize, f64>) -> Result<Self> {
        let diag_pos = (0..matrix.ncols())
            .map(|j| matrix.col_ptr()[j] + matrix.row_idx_of_col_raw(j).iter().position(|&r| r == j).expect("the diagonal is in the pattern"))
            .collect();
        let symbolic = SymbolicLlt::try_new(matrix.symbolic(), Side::Lower).map_err(|e| Error::Numerical(format!("symbolic Cholesky of the fitting matrix: {e:?}")))?;
        Ok(Self { matrix, symbolic, diag_pos })
    }

    /// The Cholesky factor of `scale · op + diag(diag)`.
    fn factor(&self, scale: f64, diag: &[f64]) -> Result<Llt<usize, f64>> {
        let mut a = self.matrix.clone();
        for v in a.val_mut() {
            *v *= scale;
        }
        let vals = a.val_mut();
        for (j, &at) in self.diag_pos.iter().enumerate() {
            vals[at] += diag[j];
        }
        Llt::try_new_with_symbolic(self.symbolic.clone(), a.as_ref(), Side::Lower).map_err(|e| Error::Numerical(format!("Cholesky of the fitting matrix: {e:?}")))
    }
}

fn validate(template: &TriMesh, markers: &[Marker], options: &FitOptions) -> Result<()> {
    MeshDefects::of(template).check("the template", true)?;
    let n = template.n_vertices();
    if markers.len() < 3 {
        return Err(Error::InvalidInput(format!("template fitting needs at least 3 markers, got {}", markers.len())));
    }
    let mut seen = vec![false; n];
    for (k, m) in markers.iter().enumerate() {
        if m.vertex >= n {
            return Err(Error::IndexOutOfRange { what: "marker template vertex", index: m.vertex, len: n });
        }
        if m.point.iter().any(|c| !c.is_finite()) {
            return Err(Error::NonFinite { what: "marker point", index: k });
        }
        if std::mem::replace(&mut seen[m.vertex], true) {
            return Err(Error::InvalidInput(format!("template vertex {} has two markers", m.vertex)));
        }
    }
    let positive = |x: f64| x.is_finite() && x > 0.0;
    if options.stiffness.is_empty() || !options.stiffness.iter().all(|&s| positive(s)) {
        return Err(Error::InvalidInput("the stiffness schedule must be a non-empty list of positive numbers".into()));
    }
    if !positive(options.marker_weight) || !positive(options.distance_rejection) || !(options.tolerance >= 0.0) {
        return Err(Error::InvalidInput("marker weight and distance rejection must be positive, the tolerance non-negative".into()));
    }
    if !options.graph_data.iter().all(|&g| g.is_finite() && g > 0.0) {
        return Err(Error::InvalidInput("the graph's data weights must be positive numbers".into()));
    }
    if !(options.marker_outlier >= 0.0 && options.marker_outlier.is_finite()) {
        return Err(Error::InvalidInput(format!("the marker outlier factor must be finite and non-negative, got {}", options.marker_outlier)));
    }
    if !(0.0..=1.0).contains(&options.point_to_plane) {
        return Err(Error::InvalidInput(format!("the point-to-plane share must be in [0, 1], got {}", options.point_to_plane)));
    }
    if !(0.0..=180.0).contains(&options.limb_search) {
        return Err(Error::InvalidInput(format!("the limb search must be in [0, 180] degrees, got {}", options.limb_search)));
    }
    if !(options.max_normal_angle > 0.0 && options.max_normal_angle <= 180.0) {
        return Err(Error::InvalidInput(format!("the normal angle must be in (0, 180] degrees, got {}", options.max_normal_angle)));
    }
    Ok(())
}

/// `(marker, vertex, weight)` for every vertex of every marker's patch (`rings` edges
/// around its vertex, breadth first), the weights of one patch summing to 1.
fn marker_patches(mesh: &TriMesh, markers: &[Marker], rings: usize) -> Vec<(usize, usize, f64)> {
    let adj = mesh.vertex_neighbours();
    let mut out = Vec::new();
    let mut mark = vec![usize::MAX; mesh.n_vertices()];
    for (k, m) in markers.iter().enumerate() {
        let mut patch = vec![m.vertex];
        mark[m.vertex] = k;
        let mut front = vec![m.vertex];
        for _ in 0..rings {
            let mut next = Vec::new();
            for &i in &front {
                for &j in &adj[i] {
                    if mark[j] != k {
                        mark[j] = k;
                        next.push(j);
                    }
                }
            }
            patch.extend_from_slice(&next);
            front = next;
        }
        let w = 1.0 / patch.len() as f64;
        out.extend(patch.into_iter().map(|j| (k, j, w)));
    }
    out
}

fn check_finite(x: &[Vec3]) -> Result<()> {
    match x.iter().position(|q| q.iter().any(|c| !c.is_finite())) {
        Some(i) => Err(Error::Numerical(format!("template fitting diverged: vertex {i} is not finite"))),
        None => Ok(()),
    }
}

/// Symmetric neighbour lists with the clamped, normalised cotangent weights of the mesh's
/// intrinsic Delaunay triangulation (`intrinsic`) or of its own triangles: vertex `i`'s
/// neighbours are `nbr[offsets[i]..offsets[i + 1]]`, weights `weight[..]`.
fn arap_weights(mesh: &TriMesh, intrinsic: bool) -> (Vec<usize>, Vec<usize>, Vec<f64>) {
    let v = mesh.vertices();
    let (edges, mut w) = if intrinsic {
        // Per intrinsic edge half the sum of its cotangents; two intrinsic edges between the
        // same pair of vertices (possible after flips) are summed, a loop is skipped.
        let it = crate::intrinsic::IntrinsicTriangulation::delaunay(mesh);
        let mut pairs: Vec<([usize; 2], f64)> = Vec::with_capacity(3 * it.faces().len());
        for (f, t) in it.faces().iter().enumerate() {
            let cot = it.cotangents(f);
            for k in 0..3 {
                let (i, j) = (t[(k + 1) % 3], t[(k + 2) % 3]);
                if i != j {
                    pairs.push((crate::mesh::sorted_edge(i, j), 0.5 * cot[k]));
                }
            }
        }
        pairs.sort_by_key(|e| e.0);
        let (mut edges, mut w): (Vec<[usize; 2]>, Vec<f64>) = (Vec::new(), Vec::new());
        for (e, x) in pairs {
            if edges.last() == Some(&e) {
                *w.last_mut().expect("pushed with the edge") += x;
            } else {
                edges.push(e);
                w.push(x);
            }
        }
        (edges, w)
    } else {
        let edges = mesh.edges();
        let mut w = vec![0.0; edges.len()];
        for t in mesh.faces() {
            for k in 0..3 {
                let (i, j, o) = (t[(k + 1) % 3], t[(k + 2) % 3], t[k]);
                let (a, b) = (p(v, i) - p(v, o), p(v, j) - p(v, o));
                let cross = a.cross(&b).norm();
                if cross > 0.0 {
                    let e = edges.binary_search(&crate::mesh::sorted_edge(i, j)).expect("a face edge is an edge");
                    w[e] += 0.5 * a.dot(&b) / cross;
                }
            }
        }
        (edges, w)
    };
    // Obtuse triangles give negative cotangent weights, which would make the ARAP energy
    // indefinite; a small positive floor keeps every edge in play.
    let mean_abs = w.iter().map(|x: &f64| x.abs()).sum::<f64>() / w.len().max(1) as f64;
    for x in &mut w {
        *x = x.max(0.05 * mean_abs);
    }
    let n = mesh.n_vertices();
    let mut count = vec![0usize; n + 1];
    for &[a, b] in &edges {
        count[a + 1] += 1;
        count[b + 1] += 1;
    }
    for i in 0..n {
        count[i + 1] += count[i];
    }
    let mut next = count.clone();
    let mut nbr = vec![0; 2 * edges.len()];
    let mut weight = vec![0.0; 2 * edges.len()];
    for (e, &[a, b]) in edges.iter().enumerate() {
        nbr[next[a]] = b;
        weight[next[a]] = w[e];
        next[a] += 1;
        nbr[next[b]] = a;
        weight[next[b]] = w[e];
        next[b] += 1;
    }
    let mean_sum = weight.iter().sum::<f64>() / n as f64;
    for x in &mut weight {
        *x /= mean_sum;
    }
    (count, nbr, weight)
}

/// How far each template vertex trusts the marker stage's local shape: `exp(−(g/h)²)`, `g`
/// its edge-path distance to the nearest marker, `h` the markers' median spacing (each
/// marker's edge-path distance to its nearest other marker). 1 at a marker, 0.37 at one
/// spacing, 0.02 at two; 0 where no marker is reachable.
fn marker_trust(template: &TriMesh, markers: &[Marker]) -> Result<Vec<f64>> {
    use crate::local_controls::{dijkstra_from, edge_graph};
    let n = template.n_vertices();
    let sources: Vec<usize> = markers.iter().map(|m| m.vertex).collect();
    let adj = edge_graph(template, &sources, "marker template vertex")?;
    let fixed = vec![false; n];
    // One Dijkstra a marker, folded as it goes (#V per thread, not #markers × #V): the
    // nearest-marker distance of every vertex, and each marker's nearest other marker.
    let (g, mut spacing) = sources
        .par_iter()
        .map(|&s| {
            let mut d = vec![f64::INFINITY; n];
            d[s] = 0.0;
            dijkstra_from(&adj, &mut d, &fixed);
            let nearest = sources.iter().filter(|&&t| t != s).map(|&t| d[t]).fold(f64::INFINITY, f64::min);
            (d, vec![nearest])
        })
        .reduce(
            || (vec![f64::INFINITY; n], Vec::new()),
            |(mut a, mut sa), (b, sb)| {
                a.iter_mut().zip(&b).for_each(|(x, &y)| *x = x.min(y));
                sa.extend(sb);
                (a, sa)
            },
        );
    spacing.retain(|h| h.is_finite());
    spacing.sort_unstable_by(f64::total_cmp);
    let h = spacing.get(spacing.len() / 2).copied().unwrap_or(f64::INFINITY);
    Ok(g.iter().map(|&g| if g.is_finite() && h.is_finite() && h > 0.0 { (-(g / h).powi(2)).exp() } else { 0.0 }).collect())
}

/// The ARAP rotation of every vertex about the rest edges `e` of its ordered pairs (indexed
/// like `nbr`): the polar rotation of `Σ_j w_ij (x_i − x_j) e_ijᵀ`.
fn edge_rotations(edges: &[Vector3<f64>], x: &[Vec3], offsets: &[usize], nbr: &[usize], weight: &[f64]) -> Vec<Matrix3<f64>> {
    rotations_by(x, offsets, nbr, weight, |_, k| edges[k])
}

/// The ARAP rotation of every vertex: the polar rotation of `Σ_j w_ij (x_i − x_j)(p_i − p_j)ᵀ`.
fn rotations(rest: &[Vec3], x: &[Vec3], offsets: &[usize], nbr: &[usize], weight: &[f64]) -> Vec<Matrix3<f64>> {
    rotations_by(x, offsets, nbr, weight, |i, k| p(rest, i) - p(rest, nbr[k]))
}

/// The polar rotation of `Σ_k w_k (x_i − x_{nbr[k]}) e(i, k)ᵀ` for every vertex `i`.
fn rotations_by(x: &[Vec3], offsets: &[usize], nbr: &[usize], weight: &[f64], e: impl Fn(usize, usize) -> Vector3<f64> + Sync) -> Vec<Matrix3<f64>> {
    (0..x.len())
        .into_par_iter()
        .with_min_len(1024)
        .map(|i| {
            let mut cov = Matrix3::zeros();
            for k in offsets[i]..offsets[i + 1] {
                cov += weight[k] * (p(x, i) - p(x, nbr[k])) * e(i, k).transpose();
            }
            let svd = cov.svd(true, true);
            let (u, v_t) = (svd.u.expect("requested U"), svd.v_t.expect("requested Vᵀ"));
            let d = (u * v_t).determinant().signum();
            u * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * v_t
        })
        .collect()
}

struct Matches {
    points: Vec<Vec3>,
    normals: Vec<Vec3>,
    distances: Vec<f64>,
    accepted: Vec<bool>,
}

/// Closest scan points of every vertex of `x`, with the boundary, normal and distance tests.
fn closest(scan: &ScanSurface, x: &[Vec3], faces: &[[usize; 3]], options: &FitOptions, cos_max: f64, mean_edge: f64) -> Matches {
    let normals = vertex_normals_of(x, faces, NormalWeighting::Angle);
    let hits: Vec<_> = x.par_iter().with_min_len(256).map(|&q| scan.closest_point(q)).collect();
    let mut d: Vec<f64> = hits.iter().map(|h| h.distance).collect();
    d.sort_unstable_by(f64::total_cmp);
    let median = d[d.len() / 2];
    let max_distance = (options.distance_rejection * median).max(mean_edge);
    let accepted = hits
        .iter()
        .zip(&normals)
        .map(|(h, n)| {
            let cos = Vector3::from(h.normal).dot(&Vector3::from(*n));
            !(options.reject_boundary && h.on_boundary) && cos >= cos_max && h.distance <= max_distance
        })
        .collect();
    Matches { points: hits.iter().map(|h| h.point).collect(), normals: hits.iter().map(|h| h.normal).collect(), distances: hits.iter().map(|h| h.distance).collect(), accepted }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A UV sphere-like closed tube: a cylinder of radius `r` along x from 0 to `len`, `nu`
    /// rings of `nv` vertices, capped by two apex vertices; watertight and manifold.
    pub(crate) fn capsule(nu: usize, nv: usize, len: f64, r: f64) -> TriMesh {
        let mut v = Vec::new();
        for i in 0..nu {
            let xx = len * i as f64 / (nu - 1) as f64;
            for j in 0..nv {
                let a = std::f64::consts::TAU * j as f64 / nv as f64;
                v.push([xx, r * a.cos(), r * a.sin()]);
            }
        }
        let (s, e) = (v.len(), v.len() + 1);
        v.push([-r, 0.0, 0.0]);
        v.push([len + r, 0.0, 0.0]);
        let id = |i: usize, j: usize| i * nv + (j % nv);
        let mut f = Vec::new();
        for i in 0..nu - 1 {
            for j in 0..nv {
                f.push([id(i, j), id(i, j + 1), id(i + 1, j + 1)]);
                f.push([id(i, j), id(i + 1, j + 1), id(i + 1, j)]);
            }
        }
        for j in 0..nv {
            f.push([s, id(0, j + 1), id(0, j)]);
            f.push([e, id(nu - 1, j), id(nu - 1, j + 1)]);
        }
        TriMesh::new(v, f).unwrap()
    }

    /// Bends the x axis into an arc of the given total angle (about z), keeping arc length.
    pub(crate) fn bend(q: Vec3, len: f64, angle: f64) -> Vec3 {
        let radius = len / angle;
        let t = q[0] / len * angle;
        let rr = radius - q[1];
        [rr * t.sin(), radius - rr * t.cos(), q[2]]
    }

    fn markers_of(truth: &[Vec3], idx: &[usize]) -> Vec<Marker> {
        idx.iter().map(|&i| Marker { vertex: i, point: truth[i] }).collect()
    }

    fn rms(a: &[Vec3], b: &[Vec3]) -> f64 {
        (a.iter().zip(b).map(|(u, v)| (Vector3::from(*u) - Vector3::from(*v)).norm_squared()).sum::<f64>() / a.len() as f64).sqrt()
    }

    fn spread(n: usize, k: usize) -> Vec<usize> {
        (0..k).map(|i| i * n / k).collect()
    }

    #[test]
    fn fitting_a_mesh_to_itself_is_the_identity() {
        let m = capsule(20, 16, 4.0, 0.5);
        let scan = ScanSurface::new(&m).unwrap();
        let fit = fit_template(&m, &scan, &markers_of(m.vertices(), &spread(m.n_vertices(), 12)), &FitOptions::default()).unwrap();
        assert!(rms(&fit.vertices, m.vertices()) < 1e-9, "{}", rms(&fit.vertices, m.vertices()));
        assert!(fit.matched.iter().all(|&b| b));
        assert!(fit.rms_distance < 1e-9 && fit.marker_rms < 1e-9);
        // The linear start lies on the scan exactly: the graph's is not taken.
        assert!(!fit.graph_used);
    }

    /// The capsule's part beyond `x = joint` turned rigidly by `angle` about z through the joint.
    fn jointed(q: Vec3, joint: f64, angle: f64) -> Vec3 {
        if q[0] <= joint {
            return q;
        }
        let (c, s) = (angle.cos(), angle.sin());
        let (dx, dy) = (q[0] - joint, q[1]);
        [joint + c * dx - s * dy, s * dx + c * dy, q[2]]
    }

    /// Vertices of the capsule's rings whose x lies in `range`, every `step`-th ring, 4 per ring.
    fn ring_markers(nu: usize, nv: usize, len: f64, range: std::ops::Range<f64>, step: usize) -> Vec<usize> {
        (0..nu).filter(|i| range.contains(&(len * *i as f64 / (nu - 1) as f64))).step_by(step).flat_map(|i| (0..4).map(move |j| i * nv + j * nv / 4)).collect()
    }

    #[test]
    fn a_turned_segment_with_markers_only_near_its_joint_starts_from_the_graph() {
        // A tube turned by 90° at x = 4, markers on the first half and on a short stretch just
        // beyond the joint: the linear thin-plate start extrapolates that stretch's motion
        // and shears the rest of the turned half off the scan; the graph carries it rigidly,
        // so its start lies closer to the scan, is taken, and the fit ends closer to the truth.
        let (nu, nv, len, joint, angle) = (41, 12, 8.0, 4.0, std::f64::consts::FRAC_PI_2);
        let template = capsule(nu, nv, len, 0.4);
        let fine = capsule(61, 18, len, 0.4);
        let truth: Vec<Vec3> = template.vertices().iter().map(|&q| jointed(q, joint, angle)).collect();
        let scan = ScanSurface::new(&fine.with_vertices(fine.vertices().iter().map(|&q| jointed(q, joint, angle)).collect()).unwrap()).unwrap();
        let mut idx = ring_markers(nu, nv, len, 0.0..3.5, 5);
        idx.extend(ring_markers(nu, nv, len, 4.4..5.0, 2));
        let markers = markers_of(&truth, &idx);
        // The start shows after a short ICP (the schedule before issue 16's convergence
        // change, point-to-point); the default's longer point-to-plane ICP brings even the
        // sheared start back onto this clean tube, so it is checked for its end only.
        let short = FitOptions { stiffness: vec![10.0, 3.0, 1.0, 0.3, 0.1, 0.03], point_to_plane: 0.0, ..FitOptions::default() };
        let graph = fit_template(&template, &scan, &markers, &short).unwrap();
        let linear = fit_template(&template, &scan, &markers, &FitOptions { graph_nodes: 0, ..short }).unwrap();
        assert!(graph.graph_used && !linear.graph_used);
        let side = template.largest_side();
        let (eg, el) = (rms(&graph.vertices, &truth) / side, rms(&linear.vertices, &truth) / side);
        assert!(eg < 0.7 * el, "graph {eg}, linear {el}");
        let full = fit_template(&template, &scan, &markers, &FitOptions::default()).unwrap();
        let ef = rms(&full.vertices, &truth) / side;
        assert!(full.graph_used && ef <= eg && ef < 0.01, "default {ef}, short ICP {eg}");
    }


    /// The weight of the pair `(i, j)` in [`arap_weights`]' neighbour lists, if they are neighbours.
    fn pair_weight(w: &(Vec<usize>, Vec<usize>, Vec<f64>), i: usize, j: usize) -> Option<f64> {
        let (offsets, nbr, weight) = w;
        (offsets[i]..offsets[i + 1]).find(|&k| nbr[k] == j).map(|k| weight[k])
    }

    #[test]
    fn intrinsic_weights_are_the_mesh_own_where_it_is_delaunay() {
        // A patch of near-equilateral triangles is Delaunay: no flip, the same neighbours and
        // the same cotangent weights either way.
        let (m, n) = (7, 6);
        let v: Vec<Vec3> = (0..n).flat_map(|j| (0..m).map(move |i| [i as f64 + 0.5 * (j % 2) as f64, 0.866 * j as f64, 0.1 * (i * j) as f64 / 30.0])).collect();
        let mut f = Vec::new();
        for j in 0..n - 1 {
            for i in 0..m - 1 {
                let (a, b, c, d) = (j * m + i, j * m + i + 1, (j + 1) * m + i, (j + 1) * m + i + 1);
                if j % 2 == 0 { f.extend([[a, b, c], [b, d, c]]) } else { f.extend([[a, b, d], [a, d, c]]) }
            }
        }
        let mesh = TriMesh::new(v, f).unwrap();
        let (own, intrinsic) = (arap_weights(&mesh, false), arap_weights(&mesh, true));
        assert_eq!((&own.0, &own.1), (&intrinsic.0, &intrinsic.1));
        assert!(own.2.iter().zip(&intrinsic.2).all(|(a, b)| (a - b).abs() <= 1e-12 * a.abs()), "{:?} {:?}", own.2, intrinsic.2);
    }

    #[test]
    fn intrinsic_weights_replace_a_sliver_pair_long_diagonal() {
        // Two slivers on the long diagonal 0-1 of a flat rhombus, with a triangle on each outer
        // side so that the diagonal is interior: its opposite angles (about 169° each) sum past
        // π. The mesh's own weights give 0-1 a negative cotangent (clamped to the small floor)
        // and the short sides huge ones; the intrinsic triangulation flips 0-1 to 2-3, and
        // every weight is the Delaunay one, none negative.
        let v = vec![[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.1, 0.0], [0.0, -0.1, 0.0], [0.0, 1.5, 0.0], [0.0, -1.5, 0.0]];
        let f = vec![[0, 1, 2], [1, 0, 3], [2, 1, 4], [0, 2, 4], [1, 3, 5], [3, 0, 5]];
        let mesh = TriMesh::new(v, f).unwrap();
        let (own, intrinsic) = (arap_weights(&mesh, false), arap_weights(&mesh, true));
        assert!(pair_weight(&own, 0, 1).is_some() && pair_weight(&own, 2, 3).is_none());
        assert!(pair_weight(&intrinsic, 0, 1).is_none());
        let w23 = pair_weight(&intrinsic, 2, 3).expect("the flipped diagonal");
        assert_eq!(pair_weight(&intrinsic, 3, 2), Some(w23));
        assert!(intrinsic.2.iter().all(|&x| x > 0.0));
        // The mesh is flat, so the flip is exact: the weights are the cotangent weights of the
        // triangles 0-3-2 and 1-2-3. 2-3 faces the angles 2·atan(0.1) at 0 and 1 (cot 4.95
        // each), 0-2 the angles at 3 (cot 0.1) and at 4 (cot 1.5): a ratio of 4.95 / 0.8.
        let w02 = pair_weight(&intrinsic, 0, 2).unwrap();
        assert!((w23 / w02 - 4.95 / 0.8).abs() < 1e-9, "{w23} / {w02}");
        // The mesh's own: the long diagonal's cotangents (−4.95 each) are clamped to the floor.
        let own01 = pair_weight(&own, 0, 1).unwrap();
        assert!(own.2.iter().all(|&x| x >= own01) && own01 < 0.1 * pair_weight(&own, 0, 2).unwrap());
    }

    #[test]
    fn off_scan_regions_are_the_connected_runs_beyond_tau() {
        // A path 0-1-...-8: 2..=4 and 7 lie beyond tau, 5 and 6 do not.
        let adj: Vec<Vec<usize>> = (0..9).map(|i: usize| [i.wrapping_sub(1), i + 1].into_iter().filter(|&j| j < 9).collect()).collect();
        let d = [0.0, 0.3, 1.1, 1.2, 1.1, 0.3, 1.0, 1.6, 0.0];
        let mut r = off_scan_regions(&adj, &d, 1.0);
        r.iter_mut().for_each(|c| c.sort_unstable());
        assert_eq!(r, vec![vec![2, 3, 4], vec![7]]);
        assert!(off_scan_regions(&adj, &d, 1.6).is_empty());
    }

    #[test]
    fn an_end_segment_without_markers_left_off_the_scan_is_turned_onto_it() {
        // The tube's last quarter turned by 110° at x = 6, markers only up to x = 5.5: both
        // starts carry the end straight on, off the scan, where no closest point pulls it
        // round. The limb search turns it onto the part of the scan nothing explains.
        let (nu, nv, len, joint, angle) = (41, 12, 8.0, 6.0, 110f64.to_radians());
        let template = capsule(nu, nv, len, 0.4);
        let fine = capsule(61, 18, len, 0.4);
        let truth: Vec<Vec3> = template.vertices().iter().map(|&q| jointed(q, joint, angle)).collect();
        let scan = ScanSurface::new(&fine.with_vertices(fine.vertices().iter().map(|&q| jointed(q, joint, angle)).collect()).unwrap()).unwrap();
        let markers = markers_of(&truth, &ring_markers(nu, nv, len, 0.0..5.5, 4));
        let side = template.largest_side();
        let off = fit_template(&template, &scan, &markers, &FitOptions { limb_search: 0.0, ..FitOptions::default() }).unwrap();
        let on = fit_template(&template, &scan, &markers, &FitOptions::default()).unwrap();
        let (e_off, e_on) = (rms(&off.vertices, &truth) / side, rms(&on.vertices, &truth) / side);
        assert_eq!((off.limbs_turned, off.limbs_tried), (0, 0));
        // The end lies on the scan again; along this featureless tube it may still slide (with
        // true markers on the end instead: 0.015).
        let end_gap = |f: &TemplateFit| template.vertices().iter().zip(&f.distances).filter(|(q, _)| q[0] > 7.0).map(|(_, &d)| d).fold(0.0, f64::max);
        assert!(end_gap(&off) > 1.0 && end_gap(&on) < 0.05, "the end off the scan by {} (searched), {} (not)", end_gap(&on), end_gap(&off));
        assert!(on.limbs_turned == 1 && on.limbs_tried == 1 && e_on < 0.35 * e_off, "searched {e_on}, not searched {e_off}");
        // The markers reported are the user's own.
        assert!(on.rejected_markers.is_empty() && on.marker_rms < 1e-3, "{}", on.marker_rms);
        // A turn beyond the search's range is not found; the first fit then stands.
        let narrow = fit_template(&template, &scan, &markers, &FitOptions { limb_search: 40.0, ..FitOptions::default() }).unwrap();
        assert_eq!((narrow.limbs_turned, narrow.limbs_tried), (0, 0));
        assert_eq!(narrow.vertices, off.vertices);
        let bad = fit_template(&template, &scan, &markers, &FitOptions { limb_search: 200.0, ..FitOptions::default() });
        assert!(bad.unwrap_err().to_string().contains("limb search"));
    }

    #[test]
    fn recovers_a_smooth_bend_on_another_tessellation() {
        // The template: a coarse tube; the scan: a finer tube of the same shape, bent by 90°.
        let (len, angle) = (4.0, std::f64::consts::FRAC_PI_2);
        let template = capsule(25, 16, len, 0.5);
        let fine = capsule(49, 28, len, 0.5);
        let scan_mesh = fine.with_vertices(fine.vertices().iter().map(|&q| if (0.0..=len).contains(&q[0]) { bend(q, len, angle) } else { q }).collect()).unwrap();
        // The caps' apexes are outside the bent range; bend the whole cap too.
        let truth: Vec<Vec3> = template.vertices().iter().map(|&q| bend_capped(q, len, angle)).collect();
        let scan_mesh = scan_mesh.with_vertices(fine.vertices().iter().map(|&q| bend_capped(q, len, angle)).collect()).unwrap();
        let scan = ScanSurface::new(&scan_mesh).unwrap();
        let markers = markers_of(&truth, &spread(template.n_vertices(), 20));
        let fit = fit_template(&template, &scan, &markers, &FitOptions::default()).unwrap();
        let err = rms(&fit.vertices, &truth) / template.largest_side();
        let pulled = fit_template(&template, &scan, &markers, &FitOptions { start_shape: false, ..FitOptions::default() }).unwrap();
        let err_template_shape = rms(&pulled.vertices, &truth) / template.largest_side();
        // 20 markers on 402 vertices, a 28-gon scan against a 16-gon template: what is left is
        // tangential sliding along the tube, under 1% of its length with the template's
        // shape as the stiffness's rest (0.0041). This bend is exactly isometric, so keeping
        // the marker stage's shape near the markers (the default, for skin that stretches)
        // keeps some of that stage's shear too (0.0112): the price measured here.
        assert!(err_template_shape < 1e-2, "bend error with the template's shape {err_template_shape}");
        assert!(err < 1.5e-2, "bend error {err}");
        // The unbent start is far off: the fit did the work.
        assert!(rms(template.vertices(), &truth) / template.largest_side() > 0.1);
    }

    /// [`bend`] extended to the caps: beyond either end the tube continues rigidly.
    pub(crate) fn bend_capped(q: Vec3, len: f64, angle: f64) -> Vec3 {
        if q[0] <= 0.0 {
            return bend([0.0, q[1], q[2]], len, angle).map2(q[0], [1.0, 0.0, 0.0]);
        }
        if q[0] >= len {
            let dir = [angle.cos(), angle.sin(), 0.0];
            return bend([len, q[1], q[2]], len, angle).map2(q[0] - len, dir);
        }
        bend(q, len, angle)
    }

    trait Offset {
        fn map2(self, t: f64, dir: Vec3) -> Vec3;
    }
    impl Offset for Vec3 {
        fn map2(self, t: f64, dir: Vec3) -> Vec3 {
            [self[0] + t * dir[0], self[1] + t * dir[1], self[2] + t * dir[2]]
        }
    }

    #[test]
    fn recovers_a_tangential_twist_along_the_surface() {
        // The scan is the template's own surface (a finer tube), but the truth turns each ring
        // about the tube's axis by up to 30° (a smooth twist, rising along the length): every
        // vertex must slide along the surface, where the closest points say nothing and only
        // the markers and the stiffness place it.
        let (len, r) = (4.0, 0.5);
        let template = capsule(25, 16, len, r);
        let scan = ScanSurface::new(&capsule(49, 28, len, r)).unwrap();
        let twist = |q: Vec3| {
            let t = (q[0] / len).clamp(0.0, 1.0);
            let a = 30f64.to_radians() * t * t * (3.0 - 2.0 * t);
            [q[0], a.cos() * q[1] - a.sin() * q[2], a.sin() * q[1] + a.cos() * q[2]]
        };
        let truth: Vec<Vec3> = template.vertices().iter().map(|&q| twist(q)).collect();
        let fit = fit_template(&template, &scan, &markers_of(&truth, &spread(template.n_vertices(), 20)), &FitOptions::default()).unwrap();
        let side = template.largest_side();
        let (before, after) = (rms(template.vertices(), &truth) / side, rms(&fit.vertices, &truth) / side);
        // The fit stays on the surface and recovers most of the sliding.
        assert!(fit.rms_distance < 1e-3, "{}", fit.rms_distance);
        assert!(after < 0.1 * before, "twist: {after} of {before} left");
    }

    #[test]
    fn marker_trust_is_one_at_the_markers_and_falls_with_the_spacing() {
        // Rings of markers every 8 rings along a tube: the median spacing is a ring's
        // circumference step or the 8-ring gap, whichever is nearer; the trust is 1 at a
        // marker, falls monotonically along the tube away from one, and stays in (0, 1].
        let (nu, nv) = (41, 12);
        let m = capsule(nu, nv, 8.0, 0.4);
        let idx: Vec<usize> = (0..nu).step_by(8).map(|i| i * nv).collect();
        let markers = markers_of(m.vertices(), &idx);
        let t = marker_trust(&m, &markers).unwrap();
        assert!(idx.iter().all(|&i| t[i] == 1.0));
        assert!(t.iter().all(|&x| x > 0.0 && x <= 1.0));
        // Along the generator through the first ring's marker: ring 0 (marker) → ring 4 (midway).
        let along: Vec<f64> = (0..=4).map(|i| t[i * nv]).collect();
        assert!(along.windows(2).all(|w| w[1] < w[0]), "{along:?}");
        // Midway between two marker rings the nearest marker is 4 rings away: half the
        // 8-ring spacing, exp(−1/4).
        assert!((along[4] - (-0.25f64).exp()).abs() < 1e-9, "{along:?}");
    }

    #[test]
    fn a_stretch_the_markers_measure_is_kept_by_the_start_shape() {
        // Skin that stretches (a face's expression, not a limb's turn): the truth stretches
        // the tube along its length by up to 50%, unevenly (x → x + 0.25 x² / len), and the
        // scan is its surface. The markers measure the stretch; the marker stage puts it
        // between them, and a stiffness that keeps the start's shape keeps it there, while
        // one that pulls back to the template's edges slides the vertices towards their
        // unstretched spacing.
        let (len, r) = (4.0, 0.5);
        let stretch = |q: Vec3| [q[0] + 0.25 * q[0].clamp(0.0, len).powi(2) / len + if q[0] > len { 0.5 * (q[0] - len) } else { 0.0 }, q[1], q[2]];
        let template = capsule(25, 16, len, r);
        let fine = capsule(49, 28, len, r);
        let scan = ScanSurface::new(&fine.with_vertices(fine.vertices().iter().map(|&q| stretch(q)).collect()).unwrap()).unwrap();
        let truth: Vec<Vec3> = template.vertices().iter().map(|&q| stretch(q)).collect();
        let markers = markers_of(&truth, &spread(template.n_vertices(), 20));
        let side = template.largest_side();
        let kept = fit_template(&template, &scan, &markers, &FitOptions::default()).unwrap();
        let pulled = fit_template(&template, &scan, &markers, &FitOptions { start_shape: false, ..FitOptions::default() }).unwrap();
        let (ek, ep) = (rms(&kept.vertices, &truth) / side, rms(&pulled.vertices, &truth) / side);
        assert!(kept.rms_distance < 1e-3, "{}", kept.rms_distance);
        assert!(ek < 0.8 * ep, "start shape {ek}, template shape {ep}");
    }

    #[test]
    fn a_wrong_marker_is_dropped() {
        let m = capsule(20, 16, 4.0, 0.5);
        let scan = ScanSurface::new(&m).unwrap();
        let mut markers = markers_of(m.vertices(), &spread(m.n_vertices(), 16));
        let on = FitOptions { marker_outlier: 5.0, ..FitOptions::default() };
        let clean = fit_template(&m, &scan, &markers, &on).unwrap();
        assert!(clean.rejected_markers.is_empty());
        // One marker thrown 2 units off the tube.
        markers[5].point[2] += 2.0;
        let fit = fit_template(&m, &scan, &markers, &on).unwrap();
        assert_eq!(fit.rejected_markers, vec![markers[5].vertex]);
        assert!(rms(&fit.vertices, m.vertices()) < 1e-6, "{}", rms(&fit.vertices, m.vertices()));
        // Kept, it drags the fit.
        let kept = fit_template(&m, &scan, &markers, &FitOptions { marker_outlier: 0.0, ..FitOptions::default() }).unwrap();
        assert!(kept.rejected_markers.is_empty() && rms(&kept.vertices, m.vertices()) > 1e-3);
    }

    #[test]
    fn rejects_bad_input() {
        let m = capsule(6, 8, 2.0, 0.5);
        let scan = ScanSurface::new(&m).unwrap();
        let ok = markers_of(m.vertices(), &[0, 10, 20]);
        let o = FitOptions::default();
        let mut bad = ok.clone();
        bad[1].vertex = 999;
        assert!(matches!(fit_template(&m, &scan, &bad, &o), Err(Error::IndexOutOfRange { index: 999, .. })));
        let mut bad = ok.clone();
        bad[2].point[1] = f64::NAN;
        assert!(matches!(fit_template(&m, &scan, &bad, &o), Err(Error::NonFinite { what: "marker point", index: 2 })));
        let mut bad = ok.clone();
        bad[2].vertex = 0;
        assert!(fit_template(&m, &scan, &bad, &o).unwrap_err().to_string().contains("two markers"));
        assert!(fit_template(&m, &scan, &ok[..2], &o).unwrap_err().to_string().contains("at least 3"));
        let o2 = FitOptions { stiffness: vec![1.0, -1.0], ..FitOptions::default() };
        assert!(fit_template(&m, &scan, &ok, &o2).unwrap_err().to_string().contains("stiffness"));
        // A template with a zero-area triangle.
        let mut v = m.vertices().to_vec();
        let t = m.faces()[3];
        v[t[0]] = v[t[1]];
        let degenerate = m.with_vertices(v).unwrap();
        assert!(fit_template(&degenerate, &scan, &ok, &o).unwrap_err().to_string().contains("zero-area"));
    }
}
