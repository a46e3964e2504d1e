//! A pose prior learned from the training examples' control points: every internal control
//! regressed from the end effectors of its own chain, relative to an anchor effector, so the
//! IK ([`crate::ik`]) places the joints the way this character's examples do (§8).
//!
//! Examples: `P` poses of the `K` controls (`examples: #P × #K`, the model's
//! `example_controls`). The anchor `a` is the skeleton's first end effector. For an internal
//! control `c`, its inputs are the end effectors below it in the skeleton (the effectors of
//! the subtrees of its joints, the anchor excluded), or every effector but the anchor when
//! none is below it; with `x_e − x_a` stacked into `u` (`3·#inputs`), the model is
//!
//! ```text
//! x_c − x_a = Wᵀ φ(u) + b  [+ Σ_p k(u, u_p) α_p]     (ridge on features + optional RBF residual)
//! ```
//!
//! with `φ(u)` the standardised inputs `z = (u − ū)/s` (affine) or `z` and every product
//! `z_i z_j` (quadratic). Per control, leave-one-out over the examples picks the features and
//! the ridge `λ` (relative, see [`crate::ridge`]) from fixed grids, then whether a Gaussian RBF
//! interpolates the residuals and its width (a multiple of the mean pairwise input distance,
//! see [`crate::rbf`]): no tuning to a data set. With the residual kept, a training pose's own
//! effectors give back that pose exactly (unless two examples share the inputs of a control
//! and disagree on it: then their mean); leave-one-out drops it where interpolating the
//! examples generalises worse than the smooth fit (control vertices that slide on the skin
//! make near-identical inputs with different outputs). Per-chain inputs make the prior local:
//! moving one fingertip does not move the other fingers, and finger poses the examples only
//! show separately combine freely.

use crate::rbf::{RbfOptions, RbfRegressor};
use crate::regressor::Regressor;
use crate::ridge::{RidgeOptions, RidgeRegressor};
// (RidgeRegressor's λ is relative to the largest squared singular value: scale free.)
use crate::{Error, Result, Vec3};

/// The ridge `λ` grid of the leave-one-out choice (relative to the largest squared singular
/// value of the centred inputs).
const RIDGE_GRID: [f64; 7] = [0.0, 1e-6, 1e-4, 1e-3, 1e-2, 1e-1, 1.0];
/// The RBF width grid of the leave-one-out choice (multiples of the mean pairwise distance);
/// 0 is no RBF residual.
const WIDTH_GRID: [f64; 5] = [0.0, 0.25, 0.5, 1.0, 2.0];

/// The features of the regression's linear part.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Features {
    /// The standardised inputs `z`.
    Affine,
    /// `z` and every product `z_i z_j`, `i ≤ j`.
    Quadratic,
}

/// The feature map: standardisation and the chosen features.
#[derive(Debug, Clone)]
struct FeatureMap {
    kind: Features,
    mean: Vec<f64>,
    inv_scale: f64,
}

impl FeatureMap {
    fn new(kind: Features, x: &[f64], n: usize) -> FeatureMap {
        let dx = x.len() / n;
        let mean = crate::rbf::column_means(x, n, dx);
        let var = x.chunks_exact(dx).map(|r| r.iter().zip(&mean).map(|(a, m)| (a - m) * (a - m)).sum::<f64>()).sum::<f64>() / (n * dx) as f64;
        let inv_scale = if var > 0.0 { 1.0 / var.sqrt() } else { 1.0 };
        FeatureMap { kind, mean, inv_scale }
    }

    fn apply(&self, u: &[f64]) -> Vec<f64> {
        let z: Vec<f64> = u.iter().zip(&self.mean).map(|(a, m)| (a - m) * self.inv_scale).collect();
        match self.kind {
            Features::Affine => z,
            Features::Quadratic => {
                let mut f = z.clone();
                for i in 0..z.len() {
                    for j in i..z.len() {
                        f.push(z[i] * z[j]);
                    }
                }
                f
            }
        }
    }

    fn apply_rows(&self, x: &[f64], n: usize) -> Vec<f64> {
        let dx = x.len() / n;
        x.chunks_exact(dx).flat_map(|r| self.apply(r)).collect()
    }
}

/// The linear part: features, then ridge.
#[derive(Debug, Clone)]
struct Linear {
    map: FeatureMap,
    ridge: RidgeRegressor,
}

impl Linear {
    fn fit(kind: Features, x: &[f64], y: &[f64], n: usize, lam: f64) -> Result<Linear> {
        let map = FeatureMap::new(kind, x, n);
        let ridge = RidgeRegressor::fit(&map.apply_rows(x, n), y, n, RidgeOptions { regularization: lam })?;
        Ok(Linear { map, ridge })
    }

    fn predict(&self, u: &[f64]) -> Vec<f64> {
        self.ridge.predict(&self.map.apply(u))
    }
}

/// One internal control's regression.
#[derive(Debug, Clone)]
struct ControlModel {
    /// Indices into the end-effector list (never the anchor's).
    inputs: Vec<usize>,
    /// The linear part; `None` when there are no inputs (the mean offset is `constant`).
    linear: Option<Linear>,
    /// The interpolated residual of the linear part, if leave-one-out kept it.
    residual: Option<RbfRegressor>,
    /// The mean offset from the anchor, used without inputs.
    constant: Vec3,
    /// The leave-one-out choices (for reports): features, ridge λ, RBF width (0: none).
    features: Features,
    ridge: f64,
    width: f64,
}

/// A fitted pose prior over `K` controls; see the module docs.
#[derive(Debug, Clone)]
pub struct PosePrior {
    end_effectors: Vec<usize>,
    /// Per control: its model (`None` for an end effector).
    models: Vec<Option<ControlModel>>,
    n_examples: usize,
}

impl PosePrior {
    /// Fits the prior.
    ///
    /// end_effectors: the E driven controls, the anchor first; inputs_of: per control, the
    /// end-effector indices (into `end_effectors`) below it in the skeleton (may be empty);
    /// examples: #P × #K control positions. Errors on no examples, wrong counts, non-finite
    /// positions or out-of-range indices.
    pub fn fit(end_effectors: &[usize], inputs_of: &[Vec<usize>], examples: &[Vec<Vec3>]) -> Result<PosePrior> {
        let k = inputs_of.len();
        let p = examples.len();
        if p == 0 {
            return Err(Error::InvalidInput("the pose prior needs at least one example pose".into()));
        }
        if end_effectors.is_empty() {
            return Err(Error::InvalidInput("the pose prior needs at least one end effector".into()));
        }
        for (f, ex) in examples.iter().enumerate() {
            if ex.len() != k {
                return Err(Error::InvalidInput(format!("pose prior example {f} has {} control points, the skeleton {k}", ex.len())));
            }
            if let Some(c) = ex.iter().position(|q| q.iter().any(|x| !x.is_finite())) {
                return Err(Error::InvalidInput(format!("pose prior example {f}: control {c} is not finite")));
            }
        }
        let e_count = end_effectors.len();
        if let Some(&e) = end_effectors.iter().find(|&&e| e >= k) {
            return Err(Error::IndexOutOfRange { what: "pose prior end effector", index: e, len: k });
        }
        if let Some(&i) = inputs_of.iter().flatten().find(|&&i| i >= e_count) {
            return Err(Error::IndexOutOfRange { what: "pose prior input effector", index: i, len: e_count });
        }
        let anchor = end_effectors[0];
        let mut models = Vec::with_capacity(k);
        for (c, below) in inputs_of.iter().enumerate() {
            if end_effectors.contains(&c) {
                models.push(None);
                continue;
            }
            let mut inputs: Vec<usize> = below.iter().copied().filter(|&i| i != 0).collect();
            if inputs.is_empty() {
                inputs = (1..e_count).collect();
            }
            inputs.sort_unstable();
            inputs.dedup();
            let x: Vec<f64> = examples
                .iter()
                .flat_map(|ex| inputs.iter().flat_map(move |&i| (0..3).map(move |a| ex[end_effectors[i]][a] - ex[anchor][a])))
                .collect();
            let y: Vec<f64> = examples.iter().flat_map(|ex| (0..3).map(move |a| ex[c][a] - ex[anchor][a])).collect();
            models.push(Some(ControlModel::fit(inputs, &x, &y, p)?));
        }
        Ok(PosePrior { end_effectors: end_effectors.to_vec(), models, n_examples: p })
    }

    /// The number `K` of controls.
    pub fn n_controls(&self) -> usize {
        self.models.len()
    }

    /// The number `P` of examples it was fitted to.
    pub fn n_examples(&self) -> usize {
        self.n_examples
    }

    /// Per control: the end-effector indices its prediction reads (empty for an end effector).
    pub fn inputs(&self, control: usize) -> &[usize] {
        self.models[control].as_ref().map_or(&[], |m| m.inputs.as_slice())
    }

    /// Per internal control, the leave-one-out choices `(control, features, ridge λ, RBF
    /// width scale or 0 for no residual)`.
    pub fn choices(&self) -> Vec<(usize, Features, f64, f64)> {
        self.models.iter().enumerate().filter_map(|(c, m)| m.as_ref().map(|m| (c, m.features, m.ridge, m.width))).collect()
    }

    /// All K controls predicted from the E end-effector positions (`targets`, in
    /// end-effector order); the end effectors are the targets themselves.
    #[track_caller]
    pub fn predict(&self, targets: &[Vec3]) -> Vec<Vec3> {
        assert_eq!(targets.len(), self.end_effectors.len(), "one target per end effector");
        let anchor = targets[0];
        let mut out = vec![[0.0; 3]; self.models.len()];
        for (c, m) in self.models.iter().enumerate() {
            let Some(m) = m else { continue };
            let u: Vec<f64> = m.inputs.iter().flat_map(|&i| (0..3).map(move |a| targets[i][a] - anchor[a])).collect();
            let d = m.predict(&u);
            out[c] = [anchor[0] + d[0], anchor[1] + d[1], anchor[2] + d[2]];
        }
        for (i, &e) in self.end_effectors.iter().enumerate() {
            out[e] = targets[i];
        }
        out
    }
}

impl ControlModel {
    /// Fits one control: `x` is `p × 3·#inputs`, `y` is `p × 3` (offsets from the anchor).
    fn fit(inputs: Vec<usize>, x: &[f64], y: &[f64], p: usize) -> Result<ControlModel> {
        let mut constant = [0.0; 3];
        for row in y.chunks_exact(3) {
            (0..3).for_each(|a| constant[a] += row[a] / p as f64);
        }
        if inputs.is_empty() || p < 2 {
            return Ok(ControlModel { inputs, linear: None, residual: None, constant, features: Features::Affine, ridge: 0.0, width: 0.0 });
        }
        let dx = x.len() / p;
        // Leave-one-out error of a fit function over the examples.
        let loo = |fit: &dyn Fn(&[f64], &[f64], usize) -> Result<Box<dyn Fn(&[f64]) -> Vec<f64>>>| -> Result<f64> {
            let mut sum = 0.0;
            for out in 0..p {
                let keep = |m: &[f64], d: usize| -> Vec<f64> {
                    m.chunks_exact(d).enumerate().filter(|(i, _)| *i != out).flat_map(|(_, r)| r.iter().copied()).collect()
                };
                let f = fit(&keep(x, dx), &keep(y, 3), p - 1)?;
                let got = f(&x[out * dx..(out + 1) * dx]);
                sum += (0..3).map(|a| (got[a] - y[out * 3 + a]).powi(2)).sum::<f64>();
            }
            Ok(sum)
        };
        let linear_fit = |kind: Features, lam: f64| {
            move |xs: &[f64], ys: &[f64], n: usize| -> Result<Box<dyn Fn(&[f64]) -> Vec<f64>>> {
                let r = Linear::fit(kind, xs, ys, n, lam)?;
                Ok(Box::new(move |u: &[f64]| r.predict(u)))
            }
        };
        let (mut features, mut ridge) = (Features::Affine, RIDGE_GRID[0]);
        let mut best = f64::INFINITY;
        for kind in [Features::Affine, Features::Quadratic] {
            for &lam in &RIDGE_GRID {
                let err = loo(&linear_fit(kind, lam))?;
                // Strictly better only: ties keep the simpler features and the smaller λ.
                if err < best * (1.0 - 1e-9) {
                    best = err;
                    (features, ridge) = (kind, lam);
                }
            }
        }
        let both_fit = |width: f64| {
            move |xs: &[f64], ys: &[f64], n: usize| -> Result<Box<dyn Fn(&[f64]) -> Vec<f64>>> {
                let (lin, res) = fit_both(xs, ys, n, features, ridge, width)?;
                Ok(Box::new(move |u: &[f64]| match &res {
                    Some(r) => add(lin.predict(u), r.predict(u)),
                    None => lin.predict(u),
                }))
            }
        };
        let mut width = WIDTH_GRID[0];
        let mut best = f64::INFINITY;
        for &w in &WIDTH_GRID {
            let err = loo(&both_fit(w))?;
            if err < best * (1.0 - 1e-9) {
                best = err;
                width = w;
            }
        }
        let (lin, res) = fit_both(x, y, p, features, ridge, width)?;
        Ok(ControlModel { inputs, linear: Some(lin), residual: res, constant, features, ridge, width })
    }

    fn predict(&self, u: &[f64]) -> Vec<f64> {
        match (&self.linear, &self.residual) {
            (Some(l), Some(r)) => add(l.predict(u), r.predict(u)),
            (Some(l), None) => l.predict(u),
            _ => self.constant.to_vec(),
        }
    }
}

/// The linear fit and, for a width > 0, the interpolating RBF of its residuals.
fn fit_both(x: &[f64], y: &[f64], n: usize, features: Features, ridge: f64, width: f64) -> Result<(Linear, Option<RbfRegressor>)> {
    let dx = x.len() / n;
    let lin = Linear::fit(features, x, y, n, ridge)?;
    if width <= 0.0 {
        return Ok((lin, None));
    }
    let resid: Vec<f64> = (0..n)
        .flat_map(|i| {
            let got = lin.predict(&x[i * dx..(i + 1) * dx]);
            (0..3).map(move |a| y[i * 3 + a] - got[a]).collect::<Vec<_>>()
        })
        .collect();
    let res = RbfRegressor::fit(x, &resid, n, RbfOptions { width_scale: width, regularization: 1e-10 })?;
    Ok((lin, Some(res)))
}

fn add(mut a: Vec<f64>, b: Vec<f64>) -> Vec<f64> {
    a.iter_mut().zip(b).for_each(|(x, y)| *x += y);
    a
}
