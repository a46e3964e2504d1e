//! Pose-space edge stretch: what rotations cannot say about an edge (ours, beyond the paper).
//!
//! The Poisson translation solve (§6.1.3) asks every edge to be its rest vector rotated by
//! the blended bone rotation, `R̃_e d_e`. Skin that stretches or compresses (a face, a
//! joint) breaks that assumption, and the least-squares translations then compensate edge
//! by edge and drift: on the face set the paper's pipeline misses even its own training
//! poses by 2–5% of the bounding box with exact rotations. Here each training example `l`
//! contributes its own rest-frame edge, `s_e^l = R̃_e^{l −1} (x_a^l − x_b^l)` (its true edge
//! with its rotation removed), and a new pose asks for `R̃_e(c) s_e(c)` with
//! `s_e(c) = d_e + Σ_l β_l(c) (s_e^l − d_e)`: `β(c)` are Gaussian-RBF interpolation
//! coefficients over the examples' full control vectors, an affine combination that is
//! exact at every example and falls back to the mean stretch far from all of them.
//! Training poses are then reproduced up to the LBS fitting error.
//!
//! Storage `#F × #E × 3`; per frame one RBF evaluation and `O(#F·#E)` for the blend.

use crate::model_format::{Reader, Writer};
use crate::poisson_translation::PoissonTranslation;
use crate::rbf::{RbfOptions, RbfRegressor};
use crate::regressor::Regressor;
use crate::{Error, Result, Vec3};
use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;

/// A fitted edge-stretch model for one rig.
pub struct EdgeStretch {
    /// Full control vector (3K) → blend coefficients over the #F examples.
    blend: RbfRegressor,
    /// Rest edge vectors `d_e`, #E.
    rest: Vec<Vector3<f64>>,
    /// `s_e^l − d_e`, #F × #E (example-major).
    delta: Vec<Vector3<f64>>,
}

impl EdgeStretch {
    /// Fits from `examples` (#F × #V), their bone rotations `rotations` (#F × #B, the
    /// fitted `example_from_rest` rotations), the control vector of each example
    /// (`controls_x`, #F × 3K row-major) and the rig's solve (for its edges and `R̃_e`).
    pub fn fit(examples: &[Vec<Vec3>], rotations: &[Vec<Matrix3<f64>>], controls_x: &[f64], poisson: &PoissonTranslation) -> Result<Self> {
        let n = examples.len();
        if rotations.len() != n || n == 0 {
            return Err(Error::ShapeMismatch { what: "examples with bone rotations", expected: n, got: rotations.len() });
        }
        let identity: Vec<f64> = (0..n * n).map(|k| if k / n == k % n { 1.0 } else { 0.0 }).collect();
        let blend = RbfRegressor::fit(controls_x, &identity, n, RbfOptions::default())?;
        let edges = poisson.edges();
        let rest_pose = &examples[0];
        let rest: Vec<Vector3<f64>> = edges.iter().map(|&[a, b]| Vector3::from(rest_pose[a]) - Vector3::from(rest_pose[b])).collect();
        let mut delta = Vec::with_capacity(n * edges.len());
        for (ex, rot) in examples.iter().zip(rotations) {
            let r = poisson.edge_rotations(rot);
            let d: Vec<Vector3<f64>> = edges
                .par_iter()
                .zip(&r)
                .zip(&rest)
                .map(|((&[a, b], q), d0)| q.inverse_transform_vector(&(Vector3::from(ex[a]) - Vector3::from(ex[b]))) - d0)
                .collect();
            delta.extend(d);
        }
        Ok(Self { blend, rest, delta })
    }

    /// #E.
    pub fn n_edges(&self) -> usize {
        self.rest.len()
    }

    /// The control vector's dimension, 3K.
    pub fn input_dim(&self) -> usize {
        self.blend.input_dim()
    }

    /// The predicted rest-frame edges `s_e(c)`, #E, for the full control vector `x` (3K).
    pub fn predict(&self, x: &[f64]) -> Vec<Vector3<f64>> {
        let beta = self.blend.predict(x);
        let ne = self.rest.len();
        (0..ne)
            .into_par_iter()
            .with_min_len(4096)
            .map(|e| {
                let mut s = self.rest[e];
                for (l, &b) in beta.iter().enumerate() {
                    s += b * self.delta[l * ne + e];
                }
                s
            })
            .collect()
    }

    /// `β(c)`, #F, for the full control vector `x` (3K).
    #[track_caller]
    pub(crate) fn coefficients(&self, x: &[f64]) -> Vec<f64> {
        self.blend.predict(x)
    }

    /// `s_e = d_e + Σ_l β_l (s_e^l − d_e)` for the coefficients `beta` (#F).
    #[inline]
    pub(crate) fn edge(&self, e: usize, beta: &[f64]) -> Vector3<f64> {
        let ne = self.rest.len();
        let mut s = self.rest[e];
        for (l, &b) in beta.iter().enumerate() {
            s += b * self.delta[l * ne + e];
        }
        s
    }

    pub(crate) fn write(&self, w: &mut Writer) {
        self.blend.write(w);
        w.f64s(b"ESRE", &self.rest.iter().flat_map(|v| v.data.0[0]).collect::<Vec<_>>());
        w.f64s(b"ESDL", &self.delta.iter().flat_map(|v| v.data.0[0]).collect::<Vec<_>>());
    }

    pub(crate) fn read(r: &mut Reader, n_edges: usize, n_examples: usize, control_dim: usize) -> Result<Self> {
        let blend = RbfRegressor::read(r)?;
        let vecs = |flat: Vec<f64>| -> Option<Vec<Vector3<f64>>> {
            (flat.len() % 3 == 0).then(|| flat.chunks_exact(3).map(|c| Vector3::new(c[0], c[1], c[2])).collect())
        };
        let rest = vecs(r.f64s(b"ESRE")?);
        let delta = vecs(r.f64s(b"ESDL")?);
        match (rest, delta) {
            (Some(rest), Some(delta))
                if rest.len() == n_edges && delta.len() == n_edges * n_examples && blend.input_dim() == control_dim && blend.output_dim() == n_examples =>
            {
                Ok(Self { blend, rest, delta })
            }
            _ => Err(Error::Format("model file is inconsistent: edge stretch model".into())),
        }
    }
}
