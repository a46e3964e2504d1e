//! Gaussian radial-basis-function interpolation (kernel ridge regression): the `rbf`
//! baseline that reports compare kernel CCA ([`crate::kcca`]) against.
//!
//! Training samples: inputs `X` (`n × dx`, row-major) and outputs `Y` (`n × dy`,
//! row-major). With the Gaussian kernel of Eq. (2), `k(a, b) = exp(−|a − b|² / 2σ²)`, and
//! `K_il = k(x_i, x_l)`, the model is
//!
//! ```text
//! y(x) = ȳ + Σ_i k(x, x_i) a_i,     A = (K + λ I)⁺ (Y − 1 ȳᵀ)          (n × dy)
//! ```
//!
//! so it interpolates the training outputs as `λ → 0` and falls back to the mean `ȳ` far from
//! the data. The inverse is taken through the eigendecomposition of `K` with directions below
//! `1e-10·λ_max(K)` dropped, so repeated inputs do not break it.
//!
//! The kernel width is data driven and shared with kernel CCA ([`kernel_width`]):
//! `σ = width_scale · (mean distance over all pairs of training inputs)`.

use crate::regressor::Regressor;
use crate::{Error, Result};
use nalgebra::{DMatrix, SymmetricEigen};

/// Options of [`RbfRegressor::fit`].
#[derive(Debug, Clone, Copy)]
pub struct RbfOptions {
    /// `σ` as a multiple of the mean pairwise input distance (default 1).
    pub width_scale: f64,
    /// `λ`, added to the kernel matrix's unit diagonal (default 1e-8: interpolation).
    pub regularization: f64,
}

impl Default for RbfOptions {
    fn default() -> Self {
        Self { width_scale: 1.0, regularization: 1e-8 }
    }
}

/// A fitted Gaussian RBF model; see the module docs for the equations.
#[derive(Debug, Clone)]
pub struct RbfRegressor {
    /// Input dimension `dx`.
    dx: usize,
    /// Output dimension `dy`.
    dy: usize,
    /// Training inputs, `n × dx` row-major.
    centres: Vec<f64>,
    /// `1 / 2σ²`; zero for a constant model.
    inv_two_sigma2: f64,
    /// `A`, `n × dy` row-major; all zero for a constant model.
    coefficients: Vec<f64>,
    /// `ȳ`, `dy`.
    mean: Vec<f64>,
}

impl RbfRegressor {
    /// Fits the model to `n` samples: `x` is `n × dx`, `y` is `n × dy`, both row-major.
    ///
    /// With one sample, or all inputs identical, the model predicts the mean output.
    pub fn fit(x: &[f64], y: &[f64], n: usize, options: RbfOptions) -> Result<Self> {
        let (dx, dy) = sample_shapes(x, y, n)?;
        check_positive("RBF width scale", options.width_scale)?;
        check_non_negative("RBF regularisation", options.regularization)?;
        let mean = column_means(y, n, dy);
        let sigma = options.width_scale * kernel_width(x, n, dx);
        let mut model = Self { dx, dy, centres: x.to_vec(), inv_two_sigma2: 0.0, coefficients: vec![0.0; n * dy], mean };
        if n < 2 || sigma <= 0.0 {
            return Ok(model);
        }
        let inv_two_sigma2 = 1.0 / (2.0 * sigma * sigma);
        let k = kernel_matrix(x, n, dx, inv_two_sigma2);
        let eig = SymmetricEigen::new(k);
        let lam_max = eig.eigenvalues.max();
        let yc = DMatrix::from_fn(n, dy, |i, c| y[i * dy + c] - model.mean[c]);
        // A = U diag(1/(λ_k + λ)) Uᵀ Yc over the directions that are not numerically null.
        let proj = eig.eigenvectors.transpose() * &yc;
        let mut scaled = proj;
        for kk in 0..n {
            // Directions that K itself (not λ) leaves numerically null come from repeated
            // inputs; no prediction can see them, so they are dropped, not amplified by 1/λ.
            let l = eig.eigenvalues[kk];
            let s = if l > 1e-10 * lam_max { 1.0 / (l + options.regularization) } else { 0.0 };
            scaled.row_mut(kk).scale_mut(s);
        }
        let a = &eig.eigenvectors * scaled;
        for i in 0..n {
            for c in 0..dy {
                model.coefficients[i * dy + c] = a[(i, c)];
            }
        }
        model.inv_two_sigma2 = inv_two_sigma2;
        Ok(model)
    }

}

/// The data-driven kernel width: the mean Euclidean distance over all `n(n−1)/2` pairs of
/// the `n × dx` inputs `x`; zero when `n < 2` or all inputs coincide.
pub fn kernel_width(x: &[f64], n: usize, dx: usize) -> f64 {
    if n < 2 {
        return 0.0;
    }
    let mut sum = 0.0;
    for i in 0..n {
        for j in i + 1..n {
            sum += squared_distance(&x[i * dx..(i + 1) * dx], &x[j * dx..(j + 1) * dx]).sqrt();
        }
    }
    sum / (n * (n - 1) / 2) as f64
}

/// The `n × n` Gaussian kernel matrix `K_il = exp(−|x_i − x_l|² · inv_two_sigma2)`.
pub(crate) fn kernel_matrix(x: &[f64], n: usize, dx: usize, inv_two_sigma2: f64) -> DMatrix<f64> {
    DMatrix::from_fn(n, n, |i, l| {
        (-squared_distance(&x[i * dx..(i + 1) * dx], &x[l * dx..(l + 1) * dx]) * inv_two_sigma2).exp()
    })
}

pub(crate) fn squared_distance(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(p, q)| (p - q) * (p - q)).sum()
}

/// Column means of the `n × d` row-major `m`.
pub(crate) fn column_means(m: &[f64], n: usize, d: usize) -> Vec<f64> {
    let mut mean = vec![0.0; d];
    for row in m.chunks_exact(d) {
        for (s, v) in mean.iter_mut().zip(row) {
            *s += v;
        }
    }
    mean.iter_mut().for_each(|s| *s /= n as f64);
    mean
}

/// Validates a training set of `n` samples and returns `(dx, dy)`.
pub(crate) fn sample_shapes(x: &[f64], y: &[f64], n: usize) -> Result<(usize, usize)> {
    if n == 0 {
        return Err(Error::InvalidInput("regression needs at least one training sample".into()));
    }
    if x.is_empty() || x.len() % n != 0 {
        return Err(Error::ShapeMismatch { what: "training inputs (a non-zero multiple of n)", expected: n * (x.len() / n).max(1), got: x.len() });
    }
    if y.is_empty() || y.len() % n != 0 {
        return Err(Error::ShapeMismatch { what: "training outputs (a non-zero multiple of n)", expected: n * (y.len() / n).max(1), got: y.len() });
    }
    if let Some(index) = x.iter().position(|v| !v.is_finite()) {
        return Err(Error::NonFinite { what: "training input", index });
    }
    if let Some(index) = y.iter().position(|v| !v.is_finite()) {
        return Err(Error::NonFinite { what: "training output", index });
    }
    Ok((x.len() / n, y.len() / n))
}

pub(crate) fn check_positive(what: &str, v: f64) -> Result<()> {
    if v > 0.0 && v.is_finite() {
        Ok(())
    } else {
        Err(Error::InvalidInput(format!("{what} must be positive and finite, got {v}")))
    }
}

pub(crate) fn check_non_negative(what: &str, v: f64) -> Result<()> {
    if v >= 0.0 && v.is_finite() {
        Ok(())
    } else {
        Err(Error::InvalidInput(format!("{what} must be non-negative and finite, got {v}")))
    }
}

impl RbfRegressor {
    /// Appends the fitted model to a model file payload.
    pub(crate) fn write(&self, w: &mut crate::model_format::Writer) {
        w.u64(b"RBdx", self.dx as u64);
        w.u64(b"RBdy", self.dy as u64);
        w.f64s(b"RBce", &self.centres);
        w.f64(b"RBis", self.inv_two_sigma2);
        w.f64s(b"RBco", &self.coefficients);
        w.f64s(b"RBmn", &self.mean);
    }

    /// Reads a model written by [`Self::write`], checking that the shapes agree.
    pub(crate) fn read(r: &mut crate::model_format::Reader) -> Result<Self> {
        let dx = r.usize(b"RBdx")?;
        let dy = r.usize(b"RBdy")?;
        let m = Self { dx, dy, centres: r.f64s(b"RBce")?, inv_two_sigma2: r.f64(b"RBis")?, coefficients: r.f64s(b"RBco")?, mean: r.f64s(b"RBmn")? };
        let n = m.centres.len().checked_div(dx).unwrap_or(0);
        if dx == 0 || dy == 0 || m.centres.len() != n * dx || m.coefficients.len() != n * dy || m.mean.len() != dy {
            return Err(Error::Format("model file: an RBF regressor has inconsistent shapes".into()));
        }
        if m.centres.iter().any(|x| !x.is_finite()) || m.coefficients.iter().any(|x| !x.is_finite()) || m.mean.iter().any(|x| !x.is_finite()) || !m.inv_two_sigma2.is_finite() {
            return Err(Error::Format("model file: an RBF regressor holds a non-finite value".into()));
        }
        Ok(m)
    }
}

impl Regressor for RbfRegressor {
    fn input_dim(&self) -> usize {
        self.dx
    }

    fn output_dim(&self) -> usize {
        self.dy
    }

    /// Cost `O(n·(dx + dy))`.
    #[track_caller]
    fn predict_into(&self, x: &[f64], out: &mut [f64]) {
        assert_eq!(x.len(), self.dx, "RBF input has the wrong dimension");
        assert_eq!(out.len(), self.dy, "RBF output buffer has the wrong dimension");
        out.copy_from_slice(&self.mean);
        if self.inv_two_sigma2 == 0.0 {
            return;
        }
        for (centre, a) in self.centres.chunks_exact(self.dx).zip(self.coefficients.chunks_exact(self.dy)) {
            let kv = (-squared_distance(x, centre) * self.inv_two_sigma2).exp();
            for (o, &ac) in out.iter_mut().zip(a) {
                *o += kv * ac;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interpolates_training_outputs() {
        // 1-D inputs 0, 1, 2, 4; outputs 2-D.
        let x = [0.0, 1.0, 2.0, 4.0];
        let y = [1.0, 0.0, 3.0, 1.0, -2.0, 2.0, 0.5, 0.5];
        for (lambda, tol) in [(0.0, 1e-9), (1e-8, 1e-5)] {
            let m = RbfRegressor::fit(&x, &y, 4, RbfOptions { regularization: lambda, ..Default::default() }).unwrap();
            for i in 0..4 {
                let p = m.predict(&x[i..i + 1]);
                assert!((p[0] - y[2 * i]).abs() < tol && (p[1] - y[2 * i + 1]).abs() < tol, "λ {lambda} {i}: {p:?}");
            }
        }
    }

    #[test]
    fn reference_value_two_samples() {
        // x = 0, 1: mean distance 1, σ = 1, k(0,1) = e^{-1/2} =: e. y = ±1, ȳ = 0.
        // A = (K)^{-1} [−1, 1]ᵀ = [−1, 1]/(1 − e); y(0.5) = 0 by symmetry;
        // y(2) = (k(2,1) − k(2,0)) / (1 − e) = (e − e⁴)/(1 − e).
        let m = RbfRegressor::fit(&[0.0, 1.0], &[-1.0, 1.0], 2, RbfOptions { regularization: 0.0, ..Default::default() }).unwrap();
        let e = (-0.5f64).exp();
        assert!(m.predict(&[0.5])[0].abs() < 1e-12);
        let expect = (e - e.powi(4)) / (1.0 - e);
        assert!((m.predict(&[2.0])[0] - expect).abs() < 1e-12);
        assert!((kernel_width(&[0.0, 1.0, 3.0], 3, 1) - 2.0).abs() < 1e-15);
    }

    #[test]
    fn degenerate_inputs_give_the_mean() {
        let m = RbfRegressor::fit(&[1.0, 2.0], &[5.0, 7.0], 1, RbfOptions::default()).unwrap();
        assert_eq!(m.predict(&[0.0, 0.0]), vec![5.0, 7.0]);
        let m = RbfRegressor::fit(&[1.0, 1.0, 1.0], &[1.0, 2.0, 6.0], 3, RbfOptions::default()).unwrap();
        assert!((m.predict(&[1.0])[0] - 3.0).abs() < 1e-15);
        // Duplicated inputs among distinct ones: still finite, and average the duplicates.
        let m = RbfRegressor::fit(&[0.0, 0.0, 1.0], &[1.0, 3.0, 0.0], 3, RbfOptions::default()).unwrap();
        let p = m.predict(&[0.0])[0];
        assert!((p - 2.0).abs() < 1e-6, "{p}");
    }

    #[test]
    fn bad_shapes_are_errors() {
        assert!(RbfRegressor::fit(&[1.0, 2.0, 3.0], &[1.0, 2.0], 2, RbfOptions::default()).is_err());
        assert!(RbfRegressor::fit(&[], &[], 0, RbfOptions::default()).is_err());
        assert!(RbfRegressor::fit(&[f64::NAN, 1.0], &[1.0, 2.0], 2, RbfOptions::default()).is_err());
        assert!(RbfRegressor::fit(&[0.0, 1.0], &[1.0, 2.0], 2, RbfOptions { width_scale: 0.0, ..Default::default() }).is_err());
    }
}
