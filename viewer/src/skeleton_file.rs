//! `skeleton.json` as written by `python/sparsedeform/hand.py` (`_skeleton()`): ball joints
//! over the control points and the end effectors (control indices) exposed in IK mode.

use std::path::Path;

use serde::Deserialize;

/// One joint: the control point it sits on and its parent joint (`None`: a root).
#[derive(Debug, Clone, Deserialize, PartialEq)]
pub struct JointSpec {
    pub name: String,
    pub control: usize,
    pub parent: Option<usize>,
}

/// The skeleton file: joints in parent-before-child order and the end-effector controls.
#[derive(Debug, Clone, Deserialize, PartialEq)]
pub struct SkeletonFile {
    pub joints: Vec<JointSpec>,
    pub end_effectors: Vec<usize>,
}

impl SkeletonFile {
    /// Reads and checks a skeleton against a model with `n_controls` control points.
    pub fn load(path: &Path, n_controls: usize) -> Result<SkeletonFile, String> {
        let source = path.display();
        let text = std::fs::read_to_string(path).map_err(|e| format!("{source}: cannot read ({e})"))?;
        let s: SkeletonFile = serde_json::from_str(&text).map_err(|e| format!("{source}: not a skeleton file ({e})"))?;
        for (i, j) in s.joints.iter().enumerate() {
            if j.control >= n_controls {
                return Err(format!("{source}: joint {:?} is on control {}, but the model has {n_controls}", j.name, j.control));
            }
            if j.parent.is_some_and(|p| p >= i) {
                return Err(format!("{source}: joint {:?} has parent {:?}, not an earlier joint", j.name, j.parent));
            }
        }
        if let Some(&e) = s.end_effectors.iter().find(|&&e| e >= n_controls) {
            return Err(format!("{source}: end effector {e} is out of range (the model has {n_controls} controls)"));
        }
        Ok(s)
    }

    /// Bone segments between control points (joint control → parent control), for drawing.
    pub fn segments(&self) -> Vec<(usize, usize)> {
        self.joints.iter().filter_map(|j| j.parent.map(|p| (self.joints[p].control, j.control))).filter(|(a, b)| a != b).collect()
    }
}
