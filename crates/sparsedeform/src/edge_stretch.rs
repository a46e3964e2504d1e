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
    /// `s_e^l − d_e`, #E × #F (edge-major, so a frame streams it once), in `f32`: the
    /// stretch is a small correction to `d_e`, and the per-frame blend is bound by memory
    /// bandwidth. Stored in the model file as `f64` values, example-major.
    delta: Vec<[f32; 3]>,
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
        let ne = edges.len();
        let mut delta = vec![[0f32; 3]; n * ne];
        for (l, (ex, rot)) in examples.iter().zip(rotations).enumerate() {
            let r = poisson.edge_rotations(rot);
            let d: Vec<Vector3<f64>> = edges
                .par_iter()
                .zip(&r)
                .zip(&rest)
                .map(|((&[a, b], q), d0)| q.inverse_transform_vector(&(Vector3::from(ex[a]) - Vector3::from(ex[b]))) - d0)
                .collect();
            for (e, v) in d.iter().enumerate() {
                delta[e * n + l] = [v.x as f32, v.y as f32, v.z as f32];
            }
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
        (0..self.rest.len()).into_par_iter().with_min_len(4096).map(|e| self.edge(e, &beta)).collect()
    }

    /// `β(c)`, #F, for the full control vector `x` (3K).
    #[track_caller]
    pub(crate) fn coefficients(&self, x: &[f64]) -> Vec<f64> {
        self.blend.predict(x)
    }

    /// `s_e = d_e + Σ_l β_l (s_e^l − d_e)` for the coefficients `beta` (#F).
    #[inline]
    pub(crate) fn edge(&self, e: usize, beta: &[f64]) -> Vector3<f64> {
        let n = beta.len();
        let mut s = [0.0f64; 3];
        for (d, &b) in self.delta[e * n..(e + 1) * n].iter().zip(beta) {
            for k in 0..3 {
                s[k] += b * d[k] as f64;
            }
        }
        self.rest[e] + Vector3::from(s)
    }

    pub(crate) fn write(&self, w: &mut Writer) {
        self.blend.write(w);
        w.f64s(b"ESRE", &self.rest.iter().flat_map(|v| v.data.0[0]).collect::<Vec<_>>());
        let (ne, n) = (self.rest.len(), self.delta.len() / self.rest.len().max(1));
        let example_major: Vec<f64> = (0..n).flat_map(|l| (0..ne).flat_map(move |e| self.delta[e * n + l].map(f64::from))).collect();
        w.f64s(b"ESDL", &example_major);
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
                if rest.len() == n_edges
                    && delta.len() == n_edges * n_examples
                    && blend.input_dim() == control_dim
                    && blend.output_dim() == n_examples
                    && delta.iter().flatten().all(|x| x.is_finite() && x.abs() <= f32::MAX as f64) =>
            {
                let mut edge_major = vec![[0f32; 3]; delta.len()];
                for (i, v) in delta.iter().enumerate() {
                    let (l, e) = (i / n_edges, i % n_edges);
                    edge_major[e * n_examples + l] = [v.x as f32, v.y as f32, v.z as f32];
                }
                Ok(Self { blend, rest, delta: edge_major })
            }
            _ => Err(Error::Format("model file is inconsistent: edge stretch model".into())),
        }
    }
}
