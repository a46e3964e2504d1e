//! A small synthetic model and track for the tests (no Python, no data files): a square bar
//! along x bent at its middle about z, trained with the core's default method.

use sparsedeform::detail_layer::{DetailOptions, DetailSource};
use sparsedeform::model::{Model, ModelOptions};
use sparsedeform::taubin_smoothing::TaubinOptions;
use sparsedeform::Vec3;

use crate::track::Track;

/// Rings of the bar (4 vertices each).
pub const RINGS: usize = 21;

/// The bar (2 long, 0.2 × 0.2 cross-section) bent by `angle` about z at x = 1, blended
/// smoothly over the joint; and its closed triangulation.
pub fn bar(angle: f64) -> (Vec<Vec3>, Vec<[usize; 3]>) {
    let ring = [[-0.1, -0.1], [0.1, -0.1], [0.1, 0.1], [-0.1, 0.1]];
    let mut v = Vec::new();
    for i in 0..RINGS {
        let x = i as f64 / (RINGS - 1) as f64 * 2.0;
        let s = ((x - 0.9) / 0.2).clamp(0.0, 1.0);
        let a = angle * (s * s * (3.0 - 2.0 * s));
        for [y, z] in ring {
            let (px, py) = (x - 1.0, y);
            let (c, sn) = (a.cos(), a.sin());
            v.push([1.0 + c * px - sn * py, sn * px + c * py, z]);
        }
    }
    let mut f = Vec::new();
    for i in 0..RINGS - 1 {
        for k in 0..4 {
            let (a, b) = (4 * i + k, 4 * i + (k + 1) % 4);
            let (c, d) = (a + 4, b + 4);
            f.push([a, b, d]);
            f.push([a, d, c]);
        }
    }
    let l = 4 * (RINGS - 1);
    f.extend([[0, 2, 1], [0, 3, 2], [l, l + 1, l + 2], [l, l + 2, l + 3]]);
    (v, f)
}

/// Control vertices: both ends and either side of the joint.
pub fn controls() -> Vec<usize> {
    vec![0, 2, 4 * 5, 4 * 15 + 1, 4 * (RINGS - 1), 4 * (RINGS - 1) + 2]
}

/// The bar model trained on seven bends (6 abstract bones).
pub fn model() -> Model {
    let angles = [0.0, 0.3, 0.6, 0.9, -0.4, 1.2, -0.8];
    let faces = bar(0.0).1;
    let examples: Vec<Vec<Vec3>> = angles.iter().map(|&a| bar(a).0).collect();
    let options = ModelOptions { n_bones: Some(6), kc: 4, kp: 4, ..Default::default() };
    Model::fit(&examples, &faces, &controls(), 0, &options).expect("the bar trains")
}

/// Where [`detailed_model`] sits: far from the origin, so that a test of the GPU path's
/// `f32` arithmetic sees what a mesh far from the origin does to it.
pub const DETAILED_OFFSET: Vec3 = [40.0, 12.0, -25.0];

/// The bar with ring wrinkles that grow with the bend, trained with a detail layer (the
/// smoothed examples as the base, one Loop level), moved by [`DETAILED_OFFSET`].
pub fn detailed_model() -> Model {
    let angles = [0.0, 0.3, 0.6, 0.9, -0.4, 1.2, -0.8];
    let faces = bar(0.0).1;
    let examples: Vec<Vec<Vec3>> = angles
        .iter()
        .map(|&a| {
            let (v, _) = bar(a);
            v.iter()
                .enumerate()
                .map(|(i, q)| {
                    // alternate rings in and out, by more the more the bar bends
                    let s = 1.0 + 0.04 * a.abs() * if (i / 4) % 2 == 0 { 1.0 } else { -1.0 };
                    [q[0] + DETAILED_OFFSET[0], q[1] * s + DETAILED_OFFSET[1], q[2] * s + DETAILED_OFFSET[2]]
                })
                .collect()
        })
        .collect();
    let options = ModelOptions { n_bones: Some(6), kc: 4, kp: 4, ..Default::default() };
    let source = DetailSource::Smooth(TaubinOptions::default());
    Model::fit_detailed(&examples, &faces, &controls(), 0, &options, &source, &DetailOptions { levels: 1, ..Default::default() }).expect("the wrinkled bar trains")
}

/// [`track`] moved by [`DETAILED_OFFSET`], for [`detailed_model`].
pub fn detailed_track(n: usize) -> Track {
    let mut t = track(n);
    for frame in &mut t.positions {
        for p in frame.iter_mut() {
            for d in 0..3 {
                p[d] += DETAILED_OFFSET[d];
            }
        }
    }
    t
}

/// A track bending the bar from −0.6 to 0.9 over `n` frames (its controls), at 30 fps.
pub fn track(n: usize) -> Track {
    let positions = (0..n)
        .map(|f| {
            let a = -0.6 + 1.5 * f as f64 / (n - 1).max(1) as f64;
            let v = bar(a).0;
            controls().iter().map(|&c| v[c]).collect()
        })
        .collect();
    Track { positions, visible: vec![vec![true; controls().len()]; n], fps: 30.0, labels: None }
}

/// A chain skeleton over the bar's controls: the root at the left end, the right end's
/// first control (4) and the left end's second (1) as end effectors.
pub fn skeleton() -> crate::skeleton_file::SkeletonFile {
    use crate::skeleton_file::JointSpec;
    let joint = |name: &str, control, parent| JointSpec { name: name.into(), control, parent };
    crate::skeleton_file::SkeletonFile {
        joints: vec![joint("root", 0, None), joint("side", 1, Some(0)), joint("a", 2, Some(0)), joint("b", 3, Some(2)), joint("tip", 4, Some(3)), joint("tip2", 5, Some(4))],
        end_effectors: vec![1, 4],
    }
}
