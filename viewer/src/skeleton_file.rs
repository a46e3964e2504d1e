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

/// The skeleton file: joints (parents by index) and the end-effector controls.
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
            // (cycles and the rest are the core's `ik::Skeleton::new` to check)
            if j.parent.is_some_and(|p| p >= s.joints.len() || p == i) {
                return Err(format!("{source}: joint {:?} has parent {:?}, not another joint of the {}", j.name, j.parent, s.joints.len()));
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_the_hand_layout_and_rejects_bad_indices() {
        let dir = std::env::temp_dir().join(format!("sdv-skel-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("skeleton.json");
        let good = r#"{"format": "sparsedeform-skeleton", "version": 1, "labels": ["a", "b", "c"],
            "joints": [{"name": "root", "control": 0, "parent": null, "type": "ball"},
                       {"name": "b", "control": 1, "parent": 0, "type": "ball"},
                       {"name": "c", "control": 2, "parent": 1, "type": "ball"}],
            "end_effectors": [0, 2]}"#;
        std::fs::write(&path, good).unwrap();
        let s = SkeletonFile::load(&path, 3).unwrap();
        assert_eq!(s.end_effectors, vec![0, 2]);
        assert_eq!(s.segments(), vec![(0, 1), (1, 2)]);
        assert!(SkeletonFile::load(&path, 2).unwrap_err().contains("the model has 2"));
        std::fs::write(&path, good.replace(r#""parent": 1"#, r#""parent": 7"#)).unwrap();
        assert!(SkeletonFile::load(&path, 3).unwrap_err().contains("not another joint"));
        std::fs::write(&path, "{").unwrap();
        assert!(SkeletonFile::load(&path, 3).unwrap_err().contains("not a skeleton file"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
