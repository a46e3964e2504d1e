//! The skeleton file (`skeleton.json`), parsed and validated from bytes: one definition for
//! the Python `Skeleton.load` and the viewer, so both accept exactly the same files.
//!
//! ```text
//! {"format": "sparsedeform-skeleton", "version": 1,
//!  "labels": [K control labels],                                        (optional)
//!  "joints": [{"name": "palm_root", "control": 0, "parent": null, "type": "ball"}, ...],
//!  "end_effectors": [control indices, at least one]}
//! ```
//! `parent` indexes `joints`; `type` may be left out, and `"ball"` is the only joint type.
//! The tree itself (one root at least, no parent cycle) is checked by
//! [`crate::ik::Skeleton::new`], which also needs the rest positions.

use crate::ik::Joint;
use crate::{Error, Result};
use serde_json::Value;

/// The `format` value of a skeleton file.
pub const SKELETON_FORMAT: &str = "sparsedeform-skeleton";
/// The only version this build reads.
pub const SKELETON_VERSION: u64 = 1;

/// A parsed skeleton file.
#[derive(Debug, Clone, PartialEq)]
pub struct SkeletonFile {
    /// The joints, parents by index into this list.
    pub joints: Vec<Joint>,
    /// Control indices driven in IK mode, in target order (≥ 1).
    pub end_effectors: Vec<usize>,
    /// One label per control point, if the file has them.
    pub labels: Option<Vec<String>>,
}

impl SkeletonFile {
    /// Parses `bytes` (UTF-8 JSON, at most serde_json's 128 levels deep).
    ///
    /// A file that is not a skeleton file (not JSON, another `format` or `version`, fields
    /// of the wrong kind) is [`Error::Format`]; a skeleton file with impossible content (no
    /// joints or end effectors, a negative or fractional index, a joint that is its own
    /// parent or has a parent out of range, a joint type other than `ball`) is
    /// [`Error::InvalidInput`].
    pub fn from_json(bytes: &[u8]) -> Result<SkeletonFile> {
        let bytes = bytes.strip_prefix(b"\xef\xbb\xbf".as_slice()).unwrap_or(bytes);
        let v: Value = serde_json::from_slice(bytes).map_err(|e| Error::Format(format!("not a JSON skeleton file ({e})")))?;
        let Value::Object(o) = &v else {
            return Err(Error::Format(format!("not a skeleton file (expected a JSON object with \"format\": \"{SKELETON_FORMAT}\")")));
        };
        if o.get("format").and_then(Value::as_str) != Some(SKELETON_FORMAT) {
            return Err(Error::Format(format!("not a skeleton file (expected \"format\": \"{SKELETON_FORMAT}\")")));
        }
        match o.get("version") {
            Some(x) if x.as_u64() == Some(SKELETON_VERSION) => {}
            other => {
                let got = other.map_or("none".to_string(), Value::to_string);
                return Err(Error::Format(format!("unknown skeleton version {got} (this reads {SKELETON_VERSION})")));
            }
        }
        let list = |key: &str| match o.get(key) {
            Some(Value::Array(a)) => Ok(a),
            _ => Err(Error::Format(format!("\"{key}\" must be a list"))),
        };
        let (joint_values, ee_values) = (list("joints")?, list("end_effectors")?);
        if joint_values.is_empty() {
            return Err(Error::InvalidInput("the skeleton has no joints".into()));
        }
        if ee_values.is_empty() {
            return Err(Error::InvalidInput("the skeleton has no end effectors (\"end_effectors\" is empty): IK needs at least one".into()));
        }
        let n = joint_values.len();
        let mut joints = Vec::with_capacity(n);
        for (i, j) in joint_values.iter().enumerate() {
            let Value::Object(j) = j else {
                return Err(Error::InvalidInput(format!("skeleton joint {i} must be an object with a \"control\"")));
            };
            match j.get("type") {
                None => {}
                Some(Value::String(t)) if t == "ball" => {}
                Some(t) => return Err(Error::InvalidInput(format!("skeleton joint {i}: only ball joints are supported, got type {t}"))),
            }
            let name = match j.get("name") {
                None => format!("joint{i}"),
                Some(Value::String(s)) => s.clone(),
                Some(other) => return Err(Error::InvalidInput(format!("skeleton joint {i}: name {other} is not a string"))),
            };
            let control = index(j.get("control").ok_or_else(|| Error::InvalidInput(format!("skeleton joint {i} must be an object with a \"control\"")))?, &format!("joint {i} control"))?;
            let parent = match j.get("parent") {
                None | Some(Value::Null) => None,
                Some(p) => Some(index(p, &format!("joint {i} parent"))?),
            };
            if let Some(p) = parent {
                if p >= n || p == i {
                    return Err(Error::InvalidInput(format!("skeleton joint {i} ({name:?}) has parent {p}, not another joint of the {n}")));
                }
            }
            joints.push(Joint { name, control, parent });
        }
        let end_effectors = ee_values.iter().map(|e| index(e, "end effector")).collect::<Result<Vec<_>>>()?;
        let labels = match o.get("labels") {
            None | Some(Value::Null) => None,
            Some(Value::Array(a)) => Some(
                a.iter()
                    .enumerate()
                    .map(|(i, l)| l.as_str().map(str::to_string).ok_or_else(|| Error::InvalidInput(format!("skeleton label {i} is {l}, not a string"))))
                    .collect::<Result<Vec<_>>>()?,
            ),
            Some(_) => return Err(Error::Format("\"labels\" must be a list".into())),
        };
        Ok(SkeletonFile { joints, end_effectors, labels })
    }

    /// Errors unless every control index is below `n_controls` and the labels (if any) are
    /// `n_controls` many: the file fits a model with that many control points.
    pub fn check_controls(&self, n_controls: usize) -> Result<()> {
        for (i, j) in self.joints.iter().enumerate() {
            if j.control >= n_controls {
                return Err(Error::InvalidInput(format!("skeleton joint {i} ({:?}) is on control {}, but the model has {n_controls}", j.name, j.control)));
            }
        }
        if let Some(&e) = self.end_effectors.iter().find(|&&e| e >= n_controls) {
            return Err(Error::InvalidInput(format!("skeleton end effector index {e} is out of range (the model has {n_controls} controls)")));
        }
        if let Some(l) = &self.labels {
            if l.len() != n_controls {
                return Err(Error::InvalidInput(format!("skeleton: {} labels for {n_controls} control points", l.len())));
            }
        }
        Ok(())
    }
}

/// A JSON value as a non-negative integer index.
fn index(v: &Value, what: &str) -> Result<usize> {
    match v.as_u64().and_then(|x| usize::try_from(x).ok()) {
        Some(i) if !v.is_boolean() => Ok(i),
        _ if v.as_i64().is_some_and(|x| x < 0) => Err(Error::InvalidInput(format!("skeleton {what} {v} is negative"))),
        _ => Err(Error::InvalidInput(format!("skeleton {what} must be an integer index, got {v}"))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = r#"{"format": "sparsedeform-skeleton", "version": 1, "labels": ["a", "b", "c"],
        "joints": [{"name": "root", "control": 0, "parent": null, "type": "ball"},
                   {"name": "b", "control": 1, "parent": 0, "type": "ball"},
                   {"name": "c", "control": 2, "parent": 1}],
        "end_effectors": [0, 2]}"#;

    #[test]
    fn reads_the_hand_layout() {
        let s = SkeletonFile::from_json(GOOD.as_bytes()).unwrap();
        assert_eq!(s.end_effectors, vec![0, 2]);
        assert_eq!(s.joints[2], Joint { name: "c".into(), control: 2, parent: Some(1) });
        s.check_controls(3).unwrap();
        assert!(s.check_controls(2).unwrap_err().to_string().contains("the model has 2"));
    }

    #[test]
    fn bad_files_name_the_problem() {
        let cases: &[(&str, &str, &str)] = &[
            (r#""version": 1"#, r#""version": 2"#, "unknown skeleton version 2"),
            (r#""format": "sparsedeform-skeleton""#, r#""format": "other""#, "not a skeleton file"),
            (r#", "type": "ball"}"#, r#", "type": "hinge"}"#, "only ball joints"),
            (r#""end_effectors": [0, 2]"#, r#""end_effectors": []"#, "no end effectors"),
            (r#""end_effectors": [0, 2]"#, r#""end_effectors": [0, 18446744073709551616]"#, "must be an integer index"),
            (r#""end_effectors": [0, 2]"#, r#""end_effectors": [0, -2]"#, "end effector -2 is negative"),
            (r#""end_effectors": [0, 2]"#, r#""end_effectors": [0, true]"#, "must be an integer index"),
            (r#""control": 2"#, r#""control": 2.5"#, "joint 2 control must be an integer index"),
            (r#""parent": 1}"#, r#""parent": 7}"#, "not another joint"),
            (r#""parent": 1}"#, r#""parent": 2}"#, "not another joint"),
            (r#""joints": ["#, r#""joints": [3, "#, "joint 0 must be an object"),
            (r#""name": "b""#, r#""name": 5"#, "name 5 is not a string"),
        ];
        for (from, to, want) in cases {
            let text = GOOD.replacen(from, to, 1);
            assert_ne!(text, GOOD, "{from}");
            let e = SkeletonFile::from_json(text.as_bytes()).unwrap_err().to_string();
            assert!(e.contains(want), "{to}: {e}");
        }
        let labels = SkeletonFile::from_json(GOOD.replace(r#""b", "c""#, r#""b""#).as_bytes()).unwrap();
        assert!(labels.check_controls(3).unwrap_err().to_string().contains("2 labels for 3"));
        let deep = format!("{}{}", "[".repeat(100_000), "]".repeat(100_000));
        assert!(SkeletonFile::from_json(deep.as_bytes()).unwrap_err().to_string().contains("recursion limit"));
        assert!(SkeletonFile::from_json(b"\xff").unwrap_err().to_string().contains("not a JSON skeleton file"));
    }
}
