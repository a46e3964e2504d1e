//! `skeleton.json` as written by `python/sparsedeform/hand.py` (`_skeleton()`): ball joints
//! over the control points and the end effectors (control indices) exposed in IK mode.
//!
//! Parsed and validated by the core (`sparsedeform::skeleton_format`), the definition the
//! Python `Skeleton.load` uses too, so both accept exactly the same files.

use std::path::Path;

use sparsedeform::skeleton_format::SkeletonFile as CoreSkeletonFile;

/// One joint: the control point it sits on and its parent joint (`None`: a root).
#[derive(Debug, Clone, PartialEq)]
pub struct JointSpec {
    pub name: String,
    pub control: usize,
    pub parent: Option<usize>,
}

/// The skeleton file: joints (parents by index) and the end-effector controls.
#[derive(Debug, Clone, PartialEq)]
pub struct SkeletonFile {
    pub joints: Vec<JointSpec>,
    pub end_effectors: Vec<usize>,
}

impl SkeletonFile {
    /// Reads and checks a skeleton against a model with `n_controls` control points.
    pub fn load(path: &Path, n_controls: usize) -> Result<SkeletonFile, String> {
        let source = path.display();
        let bytes = crate::track::read_regular_file(path, "skeleton file")?;
        let s = CoreSkeletonFile::from_json(&bytes).map_err(|e| format!("{source}: {e}"))?;
        s.check_controls(n_controls).map_err(|e| format!("{source}: {e}"))?;
        let joints = s.joints.into_iter().map(|j| JointSpec { name: j.name, control: j.control, parent: j.parent }).collect();
        Ok(SkeletonFile { joints, end_effectors: s.end_effectors })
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
        assert!(SkeletonFile::load(&path, 3).unwrap_err().contains("not a JSON skeleton file"));
        std::fs::write(&path, good.replace(r#""version": 1"#, r#""version": 2"#)).unwrap();
        assert!(SkeletonFile::load(&path, 3).unwrap_err().contains("unknown skeleton version 2"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
