//! IK end-effector mode (§8, Fig. 12): only the skeleton's end effectors are dragged; the
//! core's damped-least-squares IK ([`sparsedeform::ik`]) places every control point.

use sparsedeform::ik::{IkOptions, Joint, Skeleton};
use sparsedeform::Vec3;

use crate::document::Document;

/// The IK rig of an open skeleton, over the model's rest controls.
pub struct IkRig {
    skeleton: Skeleton,
    options: IkOptions,
}

impl IkRig {
    /// The rig of the document's skeleton file; bone lengths from the model's rest controls.
    pub fn new(doc: &Document) -> Result<IkRig, String> {
        let file = doc.skeleton.as_ref().ok_or("IK mode needs a skeleton file")?;
        let joints = file.joints.iter().map(|j| Joint { name: j.name.clone(), control: j.control, parent: j.parent }).collect();
        let rest: Vec<Vec3> = doc.model.controls().iter().map(|&c| doc.model.rest()[c]).collect();
        let skeleton = Skeleton::new(joints, file.end_effectors.clone(), &rest).map_err(|e| format!("the skeleton does not fit the model: {e}"))?;
        Ok(IkRig { skeleton, options: IkOptions::default() })
    }

    /// The end-effector controls.
    pub fn end_effectors(&self) -> &[usize] {
        self.skeleton.end_effectors()
    }

    /// Controls of the internal joints (not end effectors), ascending.
    pub fn internal_controls(&self) -> Vec<usize> {
        self.skeleton.internal_controls()
    }

    /// Every control position (#K) after moving end effector `control` to `target`, the
    /// other end effectors held where `pose` has them; IK starts from `pose`.
    pub fn solve(&self, pose: &[Vec3], control: usize, target: Vec3) -> Result<Vec<Vec3>, String> {
        let targets: Vec<Vec3> = self.end_effectors().iter().map(|&e| if e == control { target } else { pose[e] }).collect();
        self.skeleton.solve(pose, &targets, &self.options).map(|s| s.controls).map_err(|e| format!("IK failed: {e}"))
    }
}
