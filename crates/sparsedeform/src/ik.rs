//! End-effector inverse kinematics over the control points: damped least squares
//! (Buss & Kim 2005) on a skeleton of ball-and-socket joints (§8, "End-effector-driven
//! Animation", Fig. 12).
//!
//! A skeleton places one or more joints at control points; each joint has a parent joint
//! (or none, for a root) and three rotational degrees of freedom that move its descendants.
//! Several joints may share a control: the demo hand has two roots on the palm centre so the
//! thumb and the palm move independently. The user drives a few end-effector controls (the
//! hand's palm centre and five fingertips); [`Skeleton::solve`] computes the positions of all
//! `K` controls, internal ones included, so they can drive a model trained on all of them.
//!
//! Pose representation: a world rotation `world_from_rest` per joint and a translation per
//! root. Joint `c` with parent `j` sits at `p_c = p_j + W_j · (rest_c − rest_j)`, so bone
//! lengths are those of the rest pose by construction. A root whose control is an end
//! effector is translated onto its target; other roots stay where the start pose has them.
//! The end-effector Jacobian of a world-frame rotation increment `ω_j` at joint `j` is
//! `∂p_e/∂ω_j = −[p_e − p_j]×`; each iteration solves the damped normal equations
//! `Δθ = Jᵀ (J Jᵀ + λ² I)⁻¹ e` (with the error `e` of each effector clamped, and a step that is
//! halved until the error does not grow), so singular and unreachable configurations give the
//! nearest reachable pose instead of a blow-up.
//!
//! With example poses ([`Skeleton::with_examples`]) the IK knows the character: a
//! [`PosePrior`] regressed from the examples gives every internal control from the end
//! effectors of its chain ([`IkMethod::Prior`], the rigid DLS only deciding how far each
//! target can be reached), or only the DLS's starting pose ([`IkMethod::PriorStart`]);
//! [`IkMethod::Dls`] is the paper's plain IK.

use crate::pose_prior::PosePrior;
use crate::{Error, Result, Vec3};
use nalgebra::{DMatrix, DVector, Matrix3, UnitQuaternion, Vector3};

/// One ball-and-socket (3-DoF) joint of a [`Skeleton`].
#[derive(Debug, Clone, PartialEq)]
pub struct Joint {
    /// A readable name (the skeleton file's label), for messages.
    pub name: String,
    /// The control point the joint sits at (index into the `K` controls).
    pub control: usize,
    /// The parent joint (index into the joints list); `None` for a root.
    pub parent: Option<usize>,
}

/// How [`Skeleton::solve`] places the internal controls.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum IkMethod {
    /// The paper's damped least squares from the start pose, rest bone lengths (§8).
    #[default]
    Dls,
    /// Damped least squares started from the pose prior's prediction instead of the start
    /// pose (needs [`Skeleton::with_examples`]).
    PriorStart,
    /// The pose prior's prediction from the targets (needs [`Skeleton::with_examples`]):
    /// the rigid DLS, started from the prior's pose, finds how far the targets can be
    /// reached; each target it reaches to [`REACH_TOLERANCE`] is used as given, the others
    /// are replaced by the effector positions it reached, and the prior places every
    /// control from them. Reproduces a training pose from its own effectors.
    Prior,
}

/// With [`IkMethod::Prior`]: targets the rigid skeleton reaches to this fraction of the
/// [`scale`](Skeleton::scale) count as reachable and are met exactly (the examples' controls
/// slide on the skin, so their bone lengths differ slightly from the rest pose's).
pub const REACH_TOLERANCE: f64 = 1e-3;

/// Options of [`Skeleton::solve`]. Lengths are fractions of the skeleton's
/// [`scale`](Skeleton::scale) (the largest side of the rest controls' bounding box), so the
/// defaults suit any unit.
#[derive(Debug, Clone)]
pub struct IkOptions {
    /// The damping `λ` of damped least squares, as a fraction of the scale; > 0. Larger is
    /// steadier near singular poses and slower to converge. Default 0.02.
    pub damping: f64,
    /// The most DLS iterations. Default 500.
    pub max_iterations: usize,
    /// Stop once every end effector is within this fraction of the scale of its target.
    /// Default 1e-6.
    pub tolerance: f64,
    /// How the internal controls are placed. Default [`IkMethod::Dls`].
    pub method: IkMethod,
}

impl Default for IkOptions {
    fn default() -> Self {
        Self { damping: 0.02, max_iterations: 500, tolerance: 1e-6, method: IkMethod::Dls }
    }
}

/// The result of [`Skeleton::solve`].
#[derive(Debug, Clone)]
pub struct IkSolution {
    /// All `K` control positions of the solved pose (end effectors included, at their
    /// reached positions; bone lengths are the rest pose's).
    pub controls: Vec<Vec3>,
    /// The DLS iterations taken.
    pub iterations: usize,
    /// The largest distance of an end effector from its target, in the positions' units.
    pub max_error: f64,
}

/// A validated skeleton over `K` control points, with its end effectors (§8, Fig. 12).
#[derive(Debug, Clone)]
pub struct Skeleton {
    joints: Vec<Joint>,
    end_effectors: Vec<usize>,
    rest: Vec<Vec3>,
    /// The largest side of the rest controls' bounding box (> 0).
    scale: f64,
    /// Joint indices, every parent before its children.
    order: Vec<usize>,
    /// Per joint: its child joints.
    children: Vec<Vec<usize>>,
    /// Per control: the first joint at it (all joints at one control coincide).
    joint_of_control: Vec<usize>,
    /// Per joint: the joints of its subtree, itself first, parents before children.
    subtree: Vec<Vec<usize>>,
    /// Per end effector: the strict ancestors of its joint that move it (empty for a root).
    movers: Vec<Vec<usize>>,
    /// The joints with a column in the Jacobian (ancestors of some end effector), ascending.
    active: Vec<usize>,
    /// The pose prior of [`Self::with_examples`].
    prior: Option<PosePrior>,
}

impl Skeleton {
    /// A skeleton from its joints, end effectors and the `K` rest positions of the controls.
    ///
    /// joints: ball-and-socket 3-DoF joints at control points (several joints may share a
    /// control, e.g. the hand's two roots on control 0); end_effectors: control indices the
    /// user drives; rest: the K rest positions of the control points (bone lengths come from
    /// them). Errors on an empty input, out-of-range or self-referencing indices, a parent
    /// cycle, a control without a joint, joints on one control that need not coincide,
    /// repeated end effectors, or non-finite or degenerate rest positions.
    pub fn new(joints: Vec<Joint>, end_effectors: Vec<usize>, rest: &[Vec3]) -> Result<Skeleton> {
        let k = rest.len();
        let n = joints.len();
        if k == 0 {
            return Err(Error::InvalidInput("the skeleton has no control points".into()));
        }
        if n == 0 {
            return Err(Error::InvalidInput("the skeleton has no joints".into()));
        }
        crate::mesh::validate_points("skeleton rest position", rest)?;
        for (j, joint) in joints.iter().enumerate() {
            if joint.control >= k {
                return Err(Error::IndexOutOfRange { what: "joint control", index: joint.control, len: k });
            }
            if let Some(p) = joint.parent {
                if p >= n {
                    return Err(Error::IndexOutOfRange { what: "joint parent", index: p, len: n });
                }
                if p == j {
                    return Err(Error::InvalidInput(format!("joint {j} ({}) is its own parent", joint.name)));
                }
            }
        }
        let mut children = vec![Vec::new(); n];
        for (j, joint) in joints.iter().enumerate() {
            if let Some(p) = joint.parent {
                children[p].push(j);
            }
        }
        // Topological order from the roots; joints never reached sit on a parent cycle.
        let mut order: Vec<usize> = (0..n).filter(|&j| joints[j].parent.is_none()).collect();
        if order.is_empty() {
            return Err(Error::InvalidInput("the skeleton has no root joint: its parents form a cycle".into()));
        }
        let mut head = 0;
        while head < order.len() {
            let j = order[head];
            order.extend(children[j].iter().copied());
            head += 1;
        }
        if order.len() < n {
            let mut seen = vec![false; n];
            order.iter().for_each(|&j| seen[j] = true);
            let j = seen.iter().position(|s| !s).expect("an unreached joint");
            return Err(Error::InvalidInput(format!("joint {j} ({}) is on a parent cycle", joints[j].name)));
        }
        let mut joint_of_control = vec![usize::MAX; k];
        for (j, joint) in joints.iter().enumerate() {
            if joint_of_control[joint.control] == usize::MAX {
                joint_of_control[joint.control] = j;
            }
        }
        if let Some(c) = joint_of_control.iter().position(|&j| j == usize::MAX) {
            return Err(Error::InvalidInput(format!("control point {c} has no joint: the skeleton must cover every control")));
        }
        // Joints sharing a control coincide in every pose only if they are all roots (one
        // shared translation) or hang from a joint at that same control (a zero-length bone).
        for (j, joint) in joints.iter().enumerate() {
            let first = joint_of_control[joint.control];
            if first == j {
                continue;
            }
            let coincide = |i: usize| joints[i].parent.is_none_or(|p| joints[p].control == joint.control);
            if !(coincide(j) && coincide(first)) {
                return Err(Error::InvalidInput(format!(
                    "joints {first} ({}) and {j} ({}) share control {} but need not coincide: joints on one control must be roots or children of a joint on it",
                    joints[first].name, joint.name, joint.control
                )));
            }
        }
        let mut seen = vec![false; k];
        for &e in &end_effectors {
            if e >= k {
                return Err(Error::IndexOutOfRange { what: "end effector", index: e, len: k });
            }
            if std::mem::replace(&mut seen[e], true) {
                return Err(Error::InvalidInput(format!("end effector {e} is listed twice")));
            }
        }
        let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
        for q in rest {
            for a in 0..3 {
                lo[a] = lo[a].min(q[a]);
                hi[a] = hi[a].max(q[a]);
            }
        }
        let scale = (0..3).map(|a| hi[a] - lo[a]).fold(0.0, f64::max);
        if scale <= 0.0 {
            return Err(Error::InvalidInput("the skeleton's rest control points all coincide".into()));
        }
        let subtree: Vec<Vec<usize>> = (0..n)
            .map(|j| {
                let mut list = vec![j];
                let mut head = 0;
                while head < list.len() {
                    let i = list[head];
                    list.extend(children[i].iter().copied());
                    head += 1;
                }
                list
            })
            .collect();
        let movers: Vec<Vec<usize>> = end_effectors
            .iter()
            .map(|&e| {
                let mut up = Vec::new();
                let mut j = joint_of_control[e];
                while let Some(p) = joints[j].parent {
                    up.push(p);
                    j = p;
                }
                up
            })
            .collect();
        let mut active: Vec<usize> = movers.iter().flatten().copied().collect();
        active.sort_unstable();
        active.dedup();
        Ok(Skeleton {
            joints,
            end_effectors,
            rest: rest.to_vec(),
            scale,
            order,
            children,
            joint_of_control,
            subtree,
            movers,
            active,
            prior: None,
        })
    }

    /// The skeleton with a [`PosePrior`] fitted to example poses (#P × #K control positions,
    /// e.g. the model's `example_controls`), for [`IkMethod::Prior`] and
    /// [`IkMethod::PriorStart`]. A control's prior inputs are the end effectors in the
    /// subtrees of its joints. Errors as [`PosePrior::fit`].
    pub fn with_examples(mut self, examples: &[Vec<Vec3>]) -> Result<Skeleton> {
        let k = self.n_controls();
        let mut below = vec![Vec::new(); k];
        for (j, joint) in self.joints.iter().enumerate() {
            for &i in &self.subtree[j] {
                let c = self.joints[i].control;
                if let Some(e) = self.end_effectors.iter().position(|&e| e == c && c != joint.control) {
                    below[joint.control].push(e);
                }
            }
        }
        self.prior = Some(PosePrior::fit(&self.end_effectors, &below, examples)?);
        Ok(self)
    }

    /// The pose prior, if [`Self::with_examples`] fitted one.
    pub fn prior(&self) -> Option<&PosePrior> {
        self.prior.as_ref()
    }

    /// The number `K` of control points.
    pub fn n_controls(&self) -> usize {
        self.rest.len()
    }

    /// The joints, as given.
    pub fn joints(&self) -> &[Joint] {
        &self.joints
    }

    /// The end-effector control indices, as given (the order of `solve`'s targets).
    pub fn end_effectors(&self) -> &[usize] {
        &self.end_effectors
    }

    /// Control indices that are not end effectors (driven by IK), ascending.
    pub fn internal_controls(&self) -> Vec<usize> {
        (0..self.n_controls()).filter(|c| !self.end_effectors.contains(c)).collect()
    }

    /// The rest positions of the controls (`K`).
    pub fn rest(&self) -> &[Vec3] {
        &self.rest
    }

    /// The length unit of [`IkOptions`]: the largest side of the rest controls' bounding box.
    pub fn scale(&self) -> f64 {
        self.scale
    }

    /// Solves for the pose whose end effectors best reach `targets`.
    ///
    /// start: K current control positions (the pose IK starts from, e.g. the previous frame;
    /// it is first fitted to the rest bone lengths); targets: one position per end effector,
    /// in end_effectors() order. Unreachable targets give the nearest reachable pose, never
    /// NaN. Errors on wrong counts, non-finite input or invalid options.
    pub fn solve(&self, start: &[Vec3], targets: &[Vec3], options: &IkOptions) -> Result<IkSolution> {
        if options.method == IkMethod::Dls {
            return self.solve_dls(start, targets, options);
        }
        let prior = self.prior.as_ref().ok_or_else(|| {
            Error::InvalidInput(format!("IK method {:?} needs the examples' poses (a pose prior); the skeleton has none", options.method))
        })?;
        self.check_counts(start, targets)?;
        let guess = prior.predict(targets);
        // Absurd targets can overflow the prior's (quadratic) prediction: start from `start`.
        let from = if guess.iter().flatten().all(|x| x.is_finite()) { &guess } else { start };
        let rigid = self.solve_dls(from, targets, options)?;
        if options.method == IkMethod::PriorStart {
            return Ok(rigid);
        }
        // Per effector: its target if the rigid skeleton reaches it, else where it got to.
        let reached: Vec<Vec3> = self
            .end_effectors
            .iter()
            .zip(targets)
            .map(|(&e, &t)| if sub(rigid.controls[e], t).norm() <= REACH_TOLERANCE * self.scale { t } else { rigid.controls[e] })
            .collect();
        let controls = prior.predict(&reached);
        crate::mesh::validate_points("IK solution", &controls)
            .map_err(|_| Error::Numerical("the pose prior produced a non-finite control position".into()))?;
        let max_error = reached.iter().zip(targets).map(|(a, b)| sub(*a, *b).norm()).fold(0.0, f64::max);
        Ok(IkSolution { controls, iterations: rigid.iterations, max_error })
    }

    /// Moves the end effectors of `pose` (#K, e.g. a keyframe being edited) to `targets`.
    /// With [`IkMethod::Prior`] every internal control moves by the prior's change between
    /// the pose's own effectors and the targets, so the controls of chains whose inputs do
    /// not move stay exactly where `pose` has them; otherwise as [`Self::solve`] from `pose`.
    pub fn edit(&self, pose: &[Vec3], targets: &[Vec3], options: &IkOptions) -> Result<IkSolution> {
        let mut sol = self.solve(pose, targets, options)?;
        if options.method == IkMethod::Prior {
            let prior = self.prior.as_ref().expect("solve checked the prior");
            let own: Vec<Vec3> = self.end_effectors.iter().map(|&e| pose[e]).collect();
            let before = prior.predict(&own);
            for c in self.internal_controls() {
                (0..3).for_each(|a| sol.controls[c][a] += pose[c][a] - before[c][a]);
            }
            crate::mesh::validate_points("IK solution", &sol.controls)
                .map_err(|_| Error::Numerical("the pose prior produced a non-finite control position".into()))?;
        }
        Ok(sol)
    }

    fn check_counts(&self, start: &[Vec3], targets: &[Vec3]) -> Result<()> {
        let k = self.n_controls();
        if start.len() != k {
            return Err(Error::ShapeMismatch { what: "IK start control count", expected: k, got: start.len() });
        }
        if targets.len() != self.end_effectors.len() {
            return Err(Error::ShapeMismatch { what: "IK target count", expected: self.end_effectors.len(), got: targets.len() });
        }
        crate::mesh::validate_points("IK start position", start)?;
        crate::mesh::validate_points("IK target", targets)
    }

    /// The plain damped least squares of [`IkMethod::Dls`] from `start`.
    fn solve_dls(&self, start: &[Vec3], targets: &[Vec3], options: &IkOptions) -> Result<IkSolution> {
        self.check_counts(start, targets)?;
        let k = self.n_controls();
        if !(options.damping.is_finite() && options.damping > 0.0) {
            return Err(Error::InvalidInput(format!("IK damping must be finite and positive, got {}", options.damping)));
        }
        if !(options.tolerance.is_finite() && options.tolerance >= 0.0) {
            return Err(Error::InvalidInput(format!("IK tolerance must be finite and non-negative, got {}", options.tolerance)));
        }
        let mut pose = self.fit_start(start, targets);
        let mut positions = self.forward(&pose);
        let rows: Vec<usize> = (0..self.end_effectors.len()).filter(|&i| !self.movers[i].is_empty()).collect();
        let errors = |p: &[Vector3<f64>]| -> Vec<Vector3<f64>> {
            self.end_effectors
                .iter()
                .zip(targets)
                .map(|(&e, t)| Vector3::from(*t) - p[self.joint_of_control[e]])
                .collect()
        };
        let max_norm = |e: &[Vector3<f64>]| e.iter().map(|v| v.norm()).fold(0.0, f64::max);
        let sum_sq = |e: &[Vector3<f64>]| e.iter().map(|v| v.norm_squared()).sum::<f64>();
        let mut err = errors(&positions);
        let tolerance = options.tolerance * self.scale;
        let lambda2 = (options.damping * self.scale).powi(2);
        // Buss & Kim's clamping of the error: far targets pull along a direction, not a jump.
        let clamp = 0.25 * self.scale;
        let mut iterations = 0;
        let col_of: Vec<Option<usize>> = {
            let mut c = vec![None; self.joints.len()];
            self.active.iter().enumerate().for_each(|(i, &j)| c[j] = Some(i));
            c
        };
        while iterations < options.max_iterations && max_norm(&err) > tolerance && !rows.is_empty() {
            iterations += 1;
            let m = 3 * rows.len();
            let nc = 3 * self.active.len();
            let mut jac = DMatrix::<f64>::zeros(m, nc);
            let mut e = DVector::<f64>::zeros(m);
            for (r, &i) in rows.iter().enumerate() {
                let pe = positions[self.joint_of_control[self.end_effectors[i]]];
                for &j in &self.movers[i] {
                    let d = pe - positions[j];
                    let c = 3 * col_of[j].expect("movers are active");
                    // ∂p_e/∂ω = −[d]×: column a is e_a × d.
                    let block = -d.cross_matrix();
                    jac.view_mut((3 * r, c), (3, 3)).copy_from(&block);
                }
                let ei = err[i];
                let n = ei.norm();
                let ei = if n > clamp { ei * (clamp / n) } else { ei };
                e.fixed_rows_mut::<3>(3 * r).copy_from(&ei);
            }
            let mut normal = &jac * jac.transpose();
            for d in 0..m {
                normal[(d, d)] += lambda2;
            }
            let Some(chol) = normal.cholesky() else {
                return Err(Error::Numerical("the damped IK normal equations are not positive definite".into()));
            };
            let dtheta = jac.transpose() * chol.solve(&e);
            // Halve the step until the error does not grow: a local minimum (the nearest
            // reachable pose) ends the iteration instead of oscillating around it.
            let before = sum_sq(&err);
            let mut step = 1.0;
            let mut accepted = false;
            for _ in 0..8 {
                let trial = self.rotate(&pose, &dtheta, step, &col_of);
                let trial_positions = self.forward(&trial);
                let trial_err = errors(&trial_positions);
                if sum_sq(&trial_err) <= before {
                    pose = trial;
                    positions = trial_positions;
                    err = trial_err;
                    accepted = true;
                    break;
                }
                step *= 0.5;
            }
            if !accepted || step * dtheta.amax() < 1e-14 {
                break;
            }
        }
        let controls: Vec<Vec3> = (0..k).map(|c| positions[self.joint_of_control[c]].into()).collect();
        crate::mesh::validate_points("IK solution", &controls)
            .map_err(|_| Error::Numerical("IK produced a non-finite control position".into()))?;
        Ok(IkSolution { controls, iterations, max_error: max_norm(&err) })
    }

    /// Solves a sequence of frames, each starting from the previous frame's solution (the
    /// first from `start`): temporally coherent poses, and few iterations per frame.
    ///
    /// targets: #F frames of one position per end effector. Errors as [`Self::solve`], naming
    /// the frame.
    pub fn solve_sequence(&self, start: &[Vec3], targets: &[Vec<Vec3>], options: &IkOptions) -> Result<Vec<IkSolution>> {
        let mut out: Vec<IkSolution> = Vec::with_capacity(targets.len());
        for (f, t) in targets.iter().enumerate() {
            let from = out.last().map_or(start, |s| s.controls.as_slice());
            let sol = self.solve(from, t, options).map_err(|e| match e {
                Error::NonFinite { what: "IK target", index } => {
                    Error::InvalidInput(format!("frame {f}: non-finite IK target of end effector {index}"))
                }
                Error::ShapeMismatch { what: "IK target count", expected, got } => {
                    Error::InvalidInput(format!("frame {f}: expected {expected} IK targets, got {got}"))
                }
                other => other,
            })?;
            out.push(sol);
        }
        Ok(out)
    }

    /// Joint world rotations fitted to the bone directions of `start`, and root positions
    /// (end-effector roots on their targets).
    fn fit_start(&self, start: &[Vec3], targets: &[Vec3]) -> Pose {
        let n = self.joints.len();
        let mut rotation = vec![UnitQuaternion::identity(); n];
        for &j in &self.order {
            let prior = self.joints[j].parent.map_or(UnitQuaternion::identity(), |p| rotation[p]);
            let c = self.joints[j].control;
            let pairs: Vec<(Vector3<f64>, Vector3<f64>)> = self.children[j]
                .iter()
                .map(|&i| {
                    let ci = self.joints[i].control;
                    (sub(self.rest[ci], self.rest[c]), sub(start[ci], start[c]))
                })
                .filter(|(r, s)| r.norm() > 1e-12 * self.scale && s.norm() > 1e-12 * self.scale)
                .collect();
            rotation[j] = fit_rotation(&pairs, prior);
        }
        let mut root = vec![Vector3::zeros(); n];
        for (j, joint) in self.joints.iter().enumerate() {
            if joint.parent.is_none() {
                root[j] = match self.end_effectors.iter().position(|&e| e == joint.control) {
                    Some(i) => Vector3::from(targets[i]),
                    None => Vector3::from(start[joint.control]),
                };
            }
        }
        Pose { rotation, root }
    }

    /// Joint positions of a pose (per joint).
    fn forward(&self, pose: &Pose) -> Vec<Vector3<f64>> {
        let mut p = vec![Vector3::zeros(); self.joints.len()];
        for &j in &self.order {
            let joint = &self.joints[j];
            p[j] = match joint.parent {
                None => pose.root[j],
                Some(q) => p[q] + pose.rotation[q] * sub(self.rest[joint.control], self.rest[self.joints[q].control]),
            };
        }
        p
    }

    /// The pose after world-frame rotation increments `step · Δθ_j` at the active joints,
    /// each applied to its subtree.
    fn rotate(&self, pose: &Pose, dtheta: &DVector<f64>, step: f64, col_of: &[Option<usize>]) -> Pose {
        let mut rotation = pose.rotation.clone();
        for &j in &self.active {
            let c = 3 * col_of[j].expect("active joint");
            let w = step * Vector3::new(dtheta[c], dtheta[c + 1], dtheta[c + 2]);
            let q = UnitQuaternion::from_scaled_axis(w);
            for &i in &self.subtree[j] {
                rotation[i] = q * rotation[i];
            }
        }
        rotation.iter_mut().for_each(|q| {
            q.renormalize();
        });
        Pose { rotation, root: pose.root.clone() }
    }
}

/// A skeleton pose: per joint a world rotation `world_from_rest`, and per root a position.
#[derive(Debug, Clone)]
struct Pose {
    rotation: Vec<UnitQuaternion<f64>>,
    root: Vec<Vector3<f64>>,
}

fn sub(a: Vec3, b: Vec3) -> Vector3<f64> {
    Vector3::from(a) - Vector3::from(b)
}

/// The rotation taking rest bone vectors `r` onto current ones `s` (pairs `(r, s)`): Kabsch
/// for two or more non-collinear bones, else the smallest turn of `prior` that aligns the
/// longest bone (the twist about it is inherited from the parent's `prior`).
fn fit_rotation(pairs: &[(Vector3<f64>, Vector3<f64>)], prior: UnitQuaternion<f64>) -> UnitQuaternion<f64> {
    if pairs.is_empty() {
        return prior;
    }
    let mut h = Matrix3::zeros();
    for (r, s) in pairs {
        // Directions only: bone lengths of the start pose are not trusted.
        h += s.normalize() * r.normalize().transpose();
    }
    let svd = h.svd(true, true);
    let sigma = svd.singular_values;
    if pairs.len() >= 2 && sigma[1] > 1e-6 * sigma[0] {
        let (u, v_t) = (svd.u.expect("requested U"), svd.v_t.expect("requested Vᵀ"));
        let d = (u * v_t).determinant().signum();
        let rot = u * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * v_t;
        return UnitQuaternion::from_rotation_matrix(&nalgebra::Rotation3::from_matrix_unchecked(rot));
    }
    let (r, s) = pairs.iter().max_by(|a, b| a.0.norm().total_cmp(&b.0.norm())).expect("non-empty");
    let from = prior * r;
    let turn = UnitQuaternion::rotation_between(&from, s).unwrap_or_else(|| {
        // Opposite directions: half a turn about any axis perpendicular to the bone.
        let axis = from.cross(&Vector3::x()).try_normalize(1e-9).unwrap_or_else(|| from.cross(&Vector3::y()).normalize());
        UnitQuaternion::from_scaled_axis(axis * std::f64::consts::PI)
    });
    turn * prior
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A small hand: palm root and thumb root on control 0, two 3-bone fingers from the palm
    /// root, a 2-bone thumb; end effectors are control 0 and the three tips.
    fn hand() -> (Vec<Joint>, Vec<usize>, Vec<Vec3>) {
        let rest: Vec<Vec3> = vec![
            [0.0, 0.0, 0.0],
            // finger a
            [0.0, 1.0, 0.0],
            [0.0, 1.5, 0.05],
            [0.0, 1.9, 0.1],
            // finger b
            [0.4, 0.95, 0.0],
            [0.45, 1.4, 0.05],
            [0.5, 1.8, 0.1],
            // thumb
            [-0.5, 0.3, 0.0],
            [-0.8, 0.6, 0.05],
        ];
        let j = |name: &str, control, parent| Joint { name: name.into(), control, parent };
        let joints = vec![
            j("palm_root", 0, None),
            j("thumb_root", 0, None),
            j("a_mcp", 1, Some(0)),
            j("a_pip", 2, Some(2)),
            j("a_tip", 3, Some(3)),
            j("b_mcp", 4, Some(0)),
            j("b_pip", 5, Some(5)),
            j("b_tip", 6, Some(6)),
            j("t_mcp", 7, Some(1)),
            j("t_tip", 8, Some(8)),
        ];
        (joints, vec![0, 3, 6, 8], rest)
    }

    fn skeleton() -> Skeleton {
        let (joints, ee, rest) = hand();
        Skeleton::new(joints, ee, &rest).unwrap()
    }

    fn dist(a: Vec3, b: Vec3) -> f64 {
        sub(a, b).norm()
    }

    /// A deterministic pseudo-random number in [−0.5, 0.5) (xorshift).
    fn rng(seed: u64) -> impl FnMut() -> f64 {
        let mut s = seed.wrapping_mul(0x9E3779B97F4A7C15) | 1;
        move || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        }
    }

    /// A reachable pose: random joint rotations and a moved root, by forward kinematics.
    fn random_pose(sk: &Skeleton, seed: u64, amplitude: f64) -> Vec<Vec3> {
        let mut next = rng(seed);
        let n = sk.joints.len();
        let mut rotation = vec![UnitQuaternion::identity(); n];
        for &j in &sk.order {
            let local = UnitQuaternion::from_scaled_axis(Vector3::new(next(), next(), next()) * amplitude);
            rotation[j] = sk.joints[j].parent.map_or(local, |p| rotation[p] * local);
        }
        let shift = Vector3::new(next(), next(), next());
        let root = (0..n).map(|j| Vector3::from(sk.rest[sk.joints[j].control]) + shift).collect();
        let p = sk.forward(&Pose { rotation, root });
        (0..sk.n_controls()).map(|c| p[sk.joint_of_control[c]].into()).collect()
    }

    fn assert_bone_lengths(sk: &Skeleton, controls: &[Vec3]) {
        for joint in &sk.joints {
            if let Some(p) = joint.parent {
                let c = joint.control;
                let q = sk.joints[p].control;
                let want = dist(sk.rest[c], sk.rest[q]);
                let got = dist(controls[c], controls[q]);
                assert!((want - got).abs() < 1e-9, "bone {} length {got} != {want}", joint.name);
            }
        }
    }

    #[test]
    fn rest_targets_give_the_rest_pose_without_iterating() {
        let sk = skeleton();
        let targets: Vec<Vec3> = sk.end_effectors().iter().map(|&e| sk.rest[e]).collect();
        let sol = sk.solve(&sk.rest, &targets, &IkOptions::default()).unwrap();
        assert_eq!(sol.iterations, 0);
        for (a, b) in sol.controls.iter().zip(&sk.rest) {
            assert!(dist(*a, *b) < 1e-12);
        }
        assert_eq!(sk.internal_controls(), vec![1, 2, 4, 5, 7]);
        assert_eq!(sk.n_controls(), 9);
    }

    #[test]
    fn reaches_reachable_targets_and_keeps_bone_lengths() {
        let sk = skeleton();
        for seed in 1..=8 {
            let truth = random_pose(&sk, seed, 0.8);
            let targets: Vec<Vec3> = sk.end_effectors().iter().map(|&e| truth[e]).collect();
            let sol = sk.solve(&sk.rest, &targets, &IkOptions::default()).unwrap();
            // Converged to the default tolerance, well inside the acceptance's 1e-3 of the bbox.
            assert!(sol.max_error <= 1e-6 * sk.scale(), "seed {seed}: error {} after {} iterations", sol.max_error, sol.iterations);
            for (&e, t) in sk.end_effectors().iter().zip(&targets) {
                assert!(dist(sol.controls[e], *t) <= 1e-3 * sk.scale());
            }
            assert_bone_lengths(&sk, &sol.controls);
            // The palm root is an end effector: it is translated exactly onto its target.
            assert!(dist(sol.controls[0], targets[0]) < 1e-12);
        }
    }

    #[test]
    fn unreachable_target_gives_the_straightened_chain_towards_it() {
        let sk = skeleton();
        let far: Vec3 = [3.0, 40.0, -5.0];
        let mut targets: Vec<Vec3> = sk.end_effectors().iter().map(|&e| sk.rest[e]).collect();
        targets[1] = far; // finger a's tip
        let sol = sk.solve(&sk.rest, &targets, &IkOptions::default()).unwrap();
        assert!(sol.controls.iter().flatten().all(|x| x.is_finite()));
        assert_bone_lengths(&sk, &sol.controls);
        // The nearest reachable point: the fully stretched chain from the fixed root.
        let reach = dist(sk.rest[1], sk.rest[0]) + dist(sk.rest[2], sk.rest[1]) + dist(sk.rest[3], sk.rest[2]);
        let best = dist(far, sk.rest[0]) - reach;
        let got = dist(sol.controls[3], far);
        assert!(got - best < 1e-4 * sk.scale(), "distance {got}, best possible {best}");
        assert!((sol.max_error - got).abs() < 1e-12);
        // Targets on top of each other (every direction degenerate) are finite too.
        let piled = vec![[0.0; 3]; 4];
        let sol = sk.solve(&sk.rest, &piled, &IkOptions::default()).unwrap();
        assert!(sol.controls.iter().flatten().all(|x| x.is_finite()));
        assert_bone_lengths(&sk, &sol.controls);
    }

    #[test]
    fn a_start_pose_with_wrong_bone_lengths_is_fitted_to_the_rest_lengths() {
        let sk = skeleton();
        let truth = random_pose(&sk, 5, 0.5);
        let stretched: Vec<Vec3> = truth.iter().map(|q| [q[0] * 1.3, q[1] * 1.3, q[2] * 1.3]).collect();
        let targets: Vec<Vec3> = sk.end_effectors().iter().map(|&e| truth[e]).collect();
        let sol = sk.solve(&stretched, &targets, &IkOptions::default()).unwrap();
        assert_bone_lengths(&sk, &sol.controls);
        assert!(sol.max_error <= 1e-3 * sk.scale());
        // Starting from the solution itself converges at once.
        let again = sk.solve(&sol.controls, &targets, &IkOptions::default()).unwrap();
        assert!(again.iterations <= 1, "{} iterations", again.iterations);
    }

    #[test]
    fn works_at_any_scale() {
        let (joints, ee, rest) = hand();
        for s in [1e-6, 1e6] {
            let scaled: Vec<Vec3> = rest.iter().map(|q| [q[0] * s, q[1] * s, q[2] * s]).collect();
            let sk = Skeleton::new(joints.clone(), ee.clone(), &scaled).unwrap();
            let truth = random_pose(&sk, 3, 0.7);
            let targets: Vec<Vec3> = sk.end_effectors().iter().map(|&e| truth[e]).collect();
            let sol = sk.solve(&scaled, &targets, &IkOptions::default()).unwrap();
            assert!(sol.max_error <= 1e-3 * sk.scale(), "scale {s}: {}", sol.max_error / sk.scale());
        }
    }

    #[test]
    fn bad_input_is_a_clear_error() {
        let (joints, ee, rest) = hand();
        let j = |name: &str, control, parent| Joint { name: name.into(), control, parent };
        // Out-of-range control, parent and end effector.
        let mut bad = joints.clone();
        bad[3].control = 99;
        assert!(matches!(Skeleton::new(bad, ee.clone(), &rest), Err(Error::IndexOutOfRange { what: "joint control", index: 99, .. })));
        let mut bad = joints.clone();
        bad[3].parent = Some(42);
        assert!(matches!(Skeleton::new(bad, ee.clone(), &rest), Err(Error::IndexOutOfRange { what: "joint parent", index: 42, .. })));
        assert!(matches!(Skeleton::new(joints.clone(), vec![0, 12], &rest), Err(Error::IndexOutOfRange { what: "end effector", .. })));
        assert!(Skeleton::new(joints.clone(), vec![3, 3], &rest).unwrap_err().to_string().contains("twice"));
        // Cycles: a joint its own parent, a two-joint loop, a skeleton without a root.
        let mut bad = joints.clone();
        bad[4].parent = Some(4);
        assert!(Skeleton::new(bad, ee.clone(), &rest).unwrap_err().to_string().contains("own parent"));
        let mut bad = joints.clone();
        bad[3].parent = Some(4); // a_pip <- a_tip <- a_pip
        assert!(Skeleton::new(bad, ee.clone(), &rest).unwrap_err().to_string().contains("cycle"));
        let cyc = vec![j("a", 0, Some(1)), j("b", 1, Some(0))];
        assert!(Skeleton::new(cyc, vec![1], &rest[..2]).unwrap_err().to_string().contains("cycle"));
        // A control without a joint; joints on one control that need not coincide.
        assert!(Skeleton::new(joints[..9].to_vec(), vec![0, 3, 6], &rest).unwrap_err().to_string().contains("control point 8 has no joint"));
        let mut bad = joints.clone();
        bad.push(j("stray", 2, Some(5)));
        assert!(Skeleton::new(bad, ee.clone(), &rest).unwrap_err().to_string().contains("share control 2"));
        // Empty and non-finite input.
        assert!(Skeleton::new(vec![], ee.clone(), &rest).is_err());
        assert!(Skeleton::new(joints.clone(), ee.clone(), &[]).is_err());
        let mut nan = rest.clone();
        nan[5][1] = f64::NAN;
        assert!(matches!(Skeleton::new(joints.clone(), ee.clone(), &nan), Err(Error::NonFinite { index: 5, .. })));
        // solve: wrong counts, NaN start or target, bad options.
        let sk = Skeleton::new(joints, ee, &rest).unwrap();
        let targets: Vec<Vec3> = sk.end_effectors().iter().map(|&e| rest[e]).collect();
        let opts = IkOptions::default();
        assert!(matches!(sk.solve(&rest[..8], &targets, &opts), Err(Error::ShapeMismatch { expected: 9, got: 8, .. })));
        assert!(matches!(sk.solve(&rest, &targets[..3], &opts), Err(Error::ShapeMismatch { expected: 4, got: 3, .. })));
        let mut t = targets.clone();
        t[2][0] = f64::NAN;
        assert!(matches!(sk.solve(&rest, &t, &opts), Err(Error::NonFinite { what: "IK target", index: 2 })));
        assert!(matches!(sk.solve(&nan, &targets, &opts), Err(Error::NonFinite { what: "IK start position", index: 5 })));
        for damping in [0.0, -1.0, f64::NAN] {
            assert!(sk.solve(&rest, &targets, &IkOptions { damping, ..opts.clone() }).unwrap_err().to_string().contains("damping"));
        }
        assert!(sk.solve(&rest, &targets, &IkOptions { tolerance: f64::NAN, ..opts }).unwrap_err().to_string().contains("tolerance"));
    }

    #[test]
    fn a_sequence_starts_each_frame_from_the_previous_one() {
        let sk = skeleton();
        let frames: Vec<Vec<Vec3>> = (0..6)
            .map(|f| {
                let truth = random_pose(&sk, 100 + f, 0.1 * f as f64);
                sk.end_effectors().iter().map(|&e| truth[e]).collect()
            })
            .collect();
        let seq = sk.solve_sequence(&sk.rest, &frames, &IkOptions::default()).unwrap();
        assert_eq!(seq.len(), 6);
        for (f, sol) in seq.iter().enumerate() {
            let one = sk.solve(if f == 0 { &sk.rest } else { &seq[f - 1].controls }, &frames[f], &IkOptions::default()).unwrap();
            assert_eq!(one.controls, sol.controls);
            assert!(sol.max_error <= 1e-3 * sk.scale());
        }
        let mut bad = frames.clone();
        bad[4][1][2] = f64::INFINITY;
        assert!(sk.solve_sequence(&sk.rest, &bad, &IkOptions::default()).unwrap_err().to_string().contains("frame 4"));
        bad[4].pop();
        assert!(sk.solve_sequence(&sk.rest, &bad, &IkOptions::default()).unwrap_err().to_string().contains("frame 4: expected 4"));
    }

    /// Example poses of the test hand: random reachable poses whose internal controls also
    /// slide a little off the bones (as control vertices on skin do); the rest pose first.
    fn examples(sk: &Skeleton, n: u64) -> Vec<Vec<Vec3>> {
        let mut out = vec![sk.rest.clone()];
        for seed in 0..n {
            let mut pose = random_pose(sk, 200 + seed, 0.6);
            let mut next = rng(900 + seed);
            for c in sk.internal_controls() {
                (0..3).for_each(|a| pose[c][a] += 0.02 * next());
            }
            out.push(pose);
        }
        out
    }

    fn with_prior() -> Skeleton {
        let sk = skeleton();
        let ex = examples(&sk, 9);
        sk.with_examples(&ex).unwrap()
    }

    fn prior_options() -> IkOptions {
        IkOptions { method: IkMethod::Prior, ..IkOptions::default() }
    }

    /// A pose of the test hand in which each chain curls by one angle (finger a, finger b,
    /// thumb), its joints turning 1, 0.8 × that about x: a one-parameter family per chain.
    fn curl_pose(sk: &Skeleton, angles: [f64; 3]) -> Vec<Vec3> {
        let n = sk.joints.len();
        let curl = |j: usize| match j {
            2 | 3 => Some(angles[0] * if j == 2 { 1.0 } else { 0.8 }),
            5 | 6 => Some(angles[1] * if j == 5 { 1.0 } else { 0.8 }),
            1 | 8 => Some(angles[2] * if j == 1 { 1.0 } else { 0.8 }),
            _ => None,
        };
        let mut rotation = vec![UnitQuaternion::identity(); n];
        for &j in &sk.order {
            let local = curl(j).map_or(UnitQuaternion::identity(), |a| UnitQuaternion::from_scaled_axis(Vector3::x() * a));
            rotation[j] = sk.joints[j].parent.map_or(local, |p| rotation[p] * local);
        }
        let root = (0..n).map(|j| Vector3::from(sk.rest[sk.joints[j].control])).collect();
        let p = sk.forward(&Pose { rotation, root });
        (0..sk.n_controls()).map(|c| p[sk.joint_of_control[c]].into()).collect()
    }

    #[test]
    fn the_prior_reproduces_every_training_pose_from_its_own_effectors() {
        // Examples where each chain's joints follow its tip: the chains curl independently.
        let sk = skeleton();
        let a = [0.0, 0.3, 0.6, 0.9, 1.2, 0.45, 0.75, 1.05];
        let ex: Vec<Vec<Vec3>> = (0..a.len()).map(|i| curl_pose(&sk, [a[i], a[(i + 3) % 8], a[(i + 5) % 8]])).collect();
        let sk = sk.with_examples(&ex).unwrap();
        let kept: Vec<usize> = sk.prior().unwrap().choices().iter().filter(|c| c.3 > 0.0).map(|c| c.0).collect();
        assert!(!kept.is_empty(), "leave-one-out kept no interpolating residual: {:?}", sk.prior().unwrap().choices());
        for (f, pose) in ex.iter().enumerate() {
            let targets: Vec<Vec3> = sk.end_effectors().iter().map(|&e| pose[e]).collect();
            let sol = sk.solve(&sk.rest, &targets, &prior_options()).unwrap();
            assert_eq!(sol.max_error, 0.0);
            for &c in &kept {
                assert!(dist(sol.controls[c], pose[c]) < 1e-7 * sk.scale(), "example {f} control {c}: {}", dist(sol.controls[c], pose[c]));
            }
            // The others come from a smooth fit that leave-one-out preferred: close, not exact.
            for c in sk.internal_controls() {
                assert!(dist(sol.controls[c], pose[c]) < 0.02 * sk.scale(), "example {f} control {c}");
            }
        }
        // A new combination of the examples' curls is predicted as well as the training poses.
        let novel = curl_pose(&sk, [0.5, 1.1, 0.2]);
        let targets: Vec<Vec3> = sk.end_effectors().iter().map(|&e| novel[e]).collect();
        let sol = sk.solve(&sk.rest, &targets, &prior_options()).unwrap();
        let dls = sk.solve(&sk.rest, &targets, &IkOptions::default()).unwrap();
        let worst = |x: &[Vec3]| sk.internal_controls().iter().map(|&c| dist(x[c], novel[c])).fold(0.0, f64::max);
        assert!(worst(&sol.controls) < 0.02 * sk.scale(), "prior {}", worst(&sol.controls));
        assert!(worst(&sol.controls) < worst(&dls.controls), "prior {} vs dls {}", worst(&sol.controls), worst(&dls.controls));
    }

    #[test]
    fn the_prior_reaches_reachable_targets_and_each_chain_reads_only_its_own_effectors() {
        let sk = with_prior();
        for seed in 1..=6 {
            let truth = random_pose(&sk, seed, 0.5);
            let targets: Vec<Vec3> = sk.end_effectors().iter().map(|&e| truth[e]).collect();
            for method in [IkMethod::Prior, IkMethod::PriorStart] {
                let sol = sk.solve(&sk.rest, &targets, &IkOptions { method, ..IkOptions::default() }).unwrap();
                assert!(sol.max_error <= 1e-3 * sk.scale(), "{method:?} seed {seed}: {}", sol.max_error);
                for (&e, t) in sk.end_effectors().iter().zip(&targets) {
                    assert!(dist(sol.controls[e], *t) <= 1e-3 * sk.scale());
                }
                if method == IkMethod::PriorStart {
                    assert_bone_lengths(&sk, &sol.controls);
                }
            }
        }
        // Finger a's controls (1, 2) read only its tip; finger b's (4, 5) only b's tip.
        let prior = sk.prior().unwrap();
        assert_eq!(prior.inputs(1), &[1]);
        assert_eq!(prior.inputs(5), &[2]);
        assert_eq!(prior.inputs(7), &[3]);
        assert!(prior.inputs(0).is_empty() && prior.inputs(3).is_empty());
        // Moving finger a's tip leaves every other control where it was.
        let ex = examples(&sk, 9);
        let mut targets: Vec<Vec3> = sk.end_effectors().iter().map(|&e| ex[2][e]).collect();
        let before = sk.solve(&sk.rest, &targets, &prior_options()).unwrap().controls;
        targets[1] = [targets[1][0] + 0.05, targets[1][1] - 0.2, targets[1][2] + 0.1];
        let after = sk.solve(&sk.rest, &targets, &prior_options()).unwrap();
        assert!(after.max_error <= 1e-3 * sk.scale());
        for c in [4, 5, 7] {
            assert_eq!(before[c], after.controls[c], "control {c} moved");
        }
        assert!(dist(before[2], after.controls[2]) > 1e-3);
    }

    #[test]
    fn edit_keeps_the_controls_of_untouched_chains() {
        let sk = with_prior();
        // A pose the prior would not give (every control nudged): only finger b's tip moves.
        let mut pose = random_pose(&sk, 42, 0.4);
        let mut next = rng(7);
        pose.iter_mut().for_each(|q| (0..3).for_each(|a| q[a] += 0.01 * next()));
        let mut targets: Vec<Vec3> = sk.end_effectors().iter().map(|&e| pose[e]).collect();
        let sol = sk.edit(&pose, &targets, &prior_options()).unwrap();
        assert!(sol.controls.iter().zip(&pose).all(|(a, b)| dist(*a, *b) < 1e-12), "an unchanged target moved a control");
        targets[2] = [targets[2][0] - 0.1, targets[2][1] - 0.15, targets[2][2] + 0.2];
        let sol = sk.edit(&pose, &targets, &prior_options()).unwrap();
        for c in [0, 1, 2, 3, 7, 8] {
            assert!(dist(sol.controls[c], pose[c]) < 1e-12, "control {c} of an untouched chain moved");
        }
        assert!(dist(sol.controls[6], targets[2]) <= 1e-3 * sk.scale());
        assert!(dist(sol.controls[5], pose[5]) > 1e-3);
    }

    #[test]
    fn the_prior_keeps_unreachable_and_absurd_targets_finite() {
        let sk = with_prior();
        let far: Vec3 = [3.0, 40.0, -5.0];
        let mut targets: Vec<Vec3> = sk.end_effectors().iter().map(|&e| sk.rest[e]).collect();
        targets[1] = far;
        let dls = sk.solve(&sk.rest, &targets, &IkOptions::default()).unwrap();
        let sol = sk.solve(&sk.rest, &targets, &prior_options()).unwrap();
        assert!(sol.controls.iter().flatten().all(|x| x.is_finite()));
        // As close as the rigid skeleton gets (the tip on the straightened chain's end).
        assert!((sol.max_error - dls.max_error).abs() < 1e-4 * sk.scale(), "{} vs {}", sol.max_error, dls.max_error);
        assert!((dist(sol.controls[3], far) - sol.max_error).abs() < 1e-12);
        // Absurd magnitudes: finite, with the far effector where the rigid chain reaches.
        for big in [1e12, 1e300, -1e300] {
            let mut t = targets.clone();
            t[2] = [big, big, -big];
            let sol = sk.solve(&sk.rest, &t, &prior_options()).unwrap();
            assert!(sol.controls.iter().flatten().all(|x| x.is_finite()), "target {big}");
            assert!(dist(sol.controls[6], sk.rest[0]) < 3.0 * sk.scale(), "target {big}: {:?}", sol.controls[6]);
        }
        let mut t = targets.clone();
        t[0][1] = f64::NAN;
        assert!(matches!(sk.solve(&sk.rest, &t, &prior_options()), Err(Error::NonFinite { what: "IK target", index: 0 })));
    }

    #[test]
    fn prior_methods_need_valid_examples() {
        let sk = skeleton();
        let targets: Vec<Vec3> = sk.end_effectors().iter().map(|&e| sk.rest[e]).collect();
        let err = sk.solve(&sk.rest, &targets, &prior_options()).unwrap_err().to_string();
        assert!(err.contains("needs the examples"), "{err}");
        assert!(skeleton().with_examples(&[]).unwrap_err().to_string().contains("at least one example"));
        let mut ex = examples(&sk, 3);
        ex[2].pop();
        assert!(skeleton().with_examples(&ex).unwrap_err().to_string().contains("example 2 has 8 control points"));
        let mut ex = examples(&sk, 3);
        ex[1][4][0] = f64::NAN;
        assert!(skeleton().with_examples(&ex).unwrap_err().to_string().contains("example 1: control 4"));
        // One example: the prior is that pose, offset with the anchor.
        let one = skeleton().with_examples(&[sk.rest.clone()]).unwrap();
        let shifted: Vec<Vec3> = targets.iter().map(|t| [t[0] + 0.5, t[1], t[2]]).collect();
        let sol = one.solve(&sk.rest, &shifted, &prior_options()).unwrap();
        assert!(dist(sol.controls[1], [sk.rest[1][0] + 0.5, sk.rest[1][1], sk.rest[1][2]]) < 1e-9);
    }
}
