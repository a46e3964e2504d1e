//! IK end-effector mode (§8, Fig. 12): only the skeleton's end effectors are dragged; the
//! core's IK ([`sparsedeform::ik`]) places every control point. When the model knows its
//! training examples' controls, the IK uses their pose prior ([`IkMethod::Prior`]): a drag
//! bends the chain the way the examples do, and chains whose end effectors do not move keep
//! their controls exactly ([`Skeleton::edit`]); otherwise the paper's plain DLS.

use sparsedeform::ik::{IkMethod, IkOptions, Joint, Skeleton};
use sparsedeform::Vec3;

use crate::document::Document;

/// The IK rig of an open skeleton, over the model's rest controls.
pub struct IkRig {
    skeleton: Skeleton,
    options: IkOptions,
}

impl IkRig {
    /// The rig of the document's skeleton file; bone lengths from the model's rest controls,
    /// the pose prior from the model's example controls when it has them.
    pub fn new(doc: &Document) -> Result<IkRig, String> {
        let prior = doc.model.example_controls().is_some();
        IkRig::with_method(doc, if prior { IkMethod::Prior } else { IkMethod::Dls })
    }

    /// The rig with an explicit IK method (the prior ones need the model's example controls).
    pub fn with_method(doc: &Document, method: IkMethod) -> Result<IkRig, String> {
        let file = doc.skeleton.as_ref().ok_or("IK mode needs a skeleton file")?;
        let joints = file.joints.iter().map(|j| Joint { name: j.name.clone(), control: j.control, parent: j.parent }).collect();
        let rest: Vec<Vec3> = doc.model.controls().iter().map(|&c| doc.model.rest()[c]).collect();
        let mut skeleton = Skeleton::new(joints, file.end_effectors.clone(), &rest).map_err(|e| format!("the skeleton does not fit the model: {e}"))?;
        if method != IkMethod::Dls {
            let examples = doc.model.example_controls().ok_or("the model does not keep its examples' controls: no pose prior")?;
            skeleton = skeleton.with_examples(&examples).map_err(|e| format!("the pose prior does not fit: {e}"))?;
        }
        Ok(IkRig { skeleton, options: IkOptions { method, ..IkOptions::default() } })
    }

    /// The IK method in use.
    pub fn method(&self) -> IkMethod {
        self.options.method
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
        self.skeleton.edit(pose, &targets, &self.options).map(|s| s.controls).map_err(|e| format!("IK failed: {e}"))
    }
}
