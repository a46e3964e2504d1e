//! Linear ridge regression from a control vector to any output vector: the `ridge`
//! baseline that reports compare kernel CCA ([`crate::kcca`]) against.
//!
//! Training samples: inputs `X` (`n × dx`) and outputs `Y` (`n × dy`), row-major. With the
//! centred data `X_c = X − 1 x̄ᵀ`, `Y_c = Y − 1 ȳᵀ` the model is
//!
//! ```text
//! y(x) = ȳ + Wᵀ (x − x̄),     W = argmin |X_c W − Y_c|² + λ s₁² |W|²      (dx × dy)
//! ```
//!
//! in closed form through the thin SVD `X_c = U S Vᵀ`: `W = V diag(s_k / (s_k² + λ s₁²)) Uᵀ Y_c`,
//! where `s₁` is the largest singular value, so `λ` is relative and scale free. The intercept
//! is not penalised. Singular values below `1e-12·s₁` are dropped, so `λ = 0` gives the
//! minimum-norm least-squares fit (exact on exactly linear data), whether `n > dx` or not.

use crate::rbf::{check_non_negative, column_means, sample_shapes};
use crate::regressor::Regressor;
use crate::{Error, Result};
use nalgebra::DMatrix;

/// Options of [`RidgeRegressor::fit`].
#[derive(Debug, Clone, Copy)]
pub struct RidgeOptions {
    /// `λ`, relative to the squared largest singular value of the centred inputs (default 1e-6).
    pub regularization: f64,
}

impl Default for RidgeOptions {
    fn default() -> Self {
        Self { regularization: 1e-6 }
    }
}

/// A fitted linear model `y = Wᵀ x + b`; see the module docs.
#[derive(Debug, Clone)]
pub struct RidgeRegressor {
    /// Input dimension `dx`.
    dx: usize,
    /// Output dimension `dy`.
    dy: usize,
    /// `W`, `dx × dy` row-major.
    weights: Vec<f64>,
    /// `b = ȳ − Wᵀ x̄`, `dy`.
    bias: Vec<f64>,
}

impl RidgeRegressor {
    /// Fits the model to `n` samples: `x` is `n × dx`, `y` is `n × dy`, both row-major.
    /// With one sample, or all inputs identical, the model predicts the mean output.
    pub fn fit(x: &[f64], y: &[f64], n: usize, options: RidgeOptions) -> Result<Self> {
        let (dx, dy) = sample_shapes(x, y, n)?;
        check_non_negative("ridge regularisation", options.regularization)?;
        let xm = column_means(x, n, dx);
        let ym = column_means(y, n, dy);
        let xc = DMatrix::from_fn(n, dx, |i, c| x[i * dx + c] - xm[c]);
        let yc = DMatrix::from_fn(n, dy, |i, c| y[i * dy + c] - ym[c]);
        let svd = xc.svd(true, true);
        let (u, vt) = (svd.u.expect("U requested"), svd.v_t.expect("Vᵀ requested"));
        let s1 = svd.singular_values.max();
        let mut w = DMatrix::<f64>::zeros(dx, dy);
        if s1 > 0.0 {
            let lam = options.regularization * s1 * s1;
            let mut uty = u.transpose() * &yc;
            for (k, &s) in svd.singular_values.iter().enumerate() {
                let f = if s > 1e-12 * s1 { s / (s * s + lam) } else { 0.0 };
                uty.row_mut(k).scale_mut(f);
            }
            w = vt.transpose() * uty;
        }
        let mut bias = ym;
        for (c, b) in bias.iter_mut().enumerate() {
            *b -= (0..dx).map(|r| w[(r, c)] * xm[r]).sum::<f64>();
        }
        let weights = (0..dx).flat_map(|r| (0..dy).map(move |c| (r, c))).map(|(r, c)| w[(r, c)]).collect();
        Ok(Self { dx, dy, weights, bias })
    }

    /// `W`, `dx × dy` row-major.
    pub fn weights(&self) -> &[f64] {
        &self.weights
    }

    /// `b`, `dy`.
    pub fn bias(&self) -> &[f64] {
        &self.bias
    }

}

impl RidgeRegressor {
    /// Appends the fitted model to a model file payload.
    pub(crate) fn write(&self, w: &mut crate::model_format::Writer) {
        w.u64(b"RGdx", self.dx as u64);
        w.u64(b"RGdy", self.dy as u64);
        w.f64s(b"RGwt", &self.weights);
        w.f64s(b"RGbi", &self.bias);
    }

    /// Reads a model written by [`Self::write`], checking that the shapes agree.
    pub(crate) fn read(r: &mut crate::model_format::Reader) -> Result<Self> {
        let dx = r.usize(b"RGdx")?;
        let dy = r.usize(b"RGdy")?;
        let m = Self { dx, dy, weights: r.f64s(b"RGwt")?, bias: r.f64s(b"RGbi")? };
        if dx == 0 || dy == 0 || dx.checked_mul(dy) != Some(m.weights.len()) || m.bias.len() != dy {
            return Err(Error::Format("model file: a ridge regressor has inconsistent shapes".into()));
        }
        if m.weights.iter().any(|x| !x.is_finite()) || m.bias.iter().any(|x| !x.is_finite()) {
            return Err(Error::Format("model file: a ridge regressor holds a non-finite value".into()));
        }
        Ok(m)
    }
}

impl Regressor for RidgeRegressor {
    fn input_dim(&self) -> usize {
        self.dx
    }

    fn output_dim(&self) -> usize {
        self.dy
    }

    /// Cost `O(dx·dy)`.
    #[track_caller]
    fn predict_into(&self, x: &[f64], out: &mut [f64]) {
        assert_eq!(x.len(), self.dx, "ridge input has the wrong dimension");
        assert_eq!(out.len(), self.dy, "ridge output buffer has the wrong dimension");
        out.copy_from_slice(&self.bias);
        for (&xr, row) in x.iter().zip(self.weights.chunks_exact(self.dy)) {
            for (o, &w) in out.iter_mut().zip(row) {
                *o += xr * w;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lcg(seed: &mut u64) -> f64 {
        *seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((*seed >> 11) as f64) / ((1u64 << 53) as f64) * 2.0 - 1.0
    }

    /// y = A x + b with A 2 × 3, b 2.
    fn linear(x: &[f64]) -> [f64; 2] {
        [1.5 * x[0] - 2.0 * x[1] + 0.5 * x[2] + 3.0, -x[0] + 0.25 * x[2] - 1.0]
    }

    #[test]
    fn exactly_linear_data_is_recovered() {
        let mut seed = 7;
        for &n in &[4usize, 6, 14, 40] {
            let x: Vec<f64> = (0..n * 3).map(|_| lcg(&mut seed)).collect();
            let y: Vec<f64> = x.chunks(3).flat_map(linear).collect();
            let m = RidgeRegressor::fit(&x, &y, n, RidgeOptions { regularization: 0.0 }).unwrap();
            let w = m.weights();
            let expect_w = [1.5, -1.0, -2.0, 0.0, 0.5, 0.25];
            for (a, b) in w.iter().zip(expect_w) {
                assert!((a - b).abs() < 1e-10 * n as f64, "n {n}: {w:?}");
            }
            assert!((m.bias()[0] - 3.0).abs() < 1e-10 && (m.bias()[1] + 1.0).abs() < 1e-10);
            let q = [0.3, -0.7, 2.0];
            let p = m.predict(&q);
            let e = linear(&q);
            assert!((p[0] - e[0]).abs() < 1e-9 && (p[1] - e[1]).abs() < 1e-9);
            // Small default regularisation: still close.
            let m = RidgeRegressor::fit(&x, &y, n, RidgeOptions::default()).unwrap();
            let p = m.predict(&q);
            assert!((p[0] - e[0]).abs() < 1e-4 && (p[1] - e[1]).abs() < 1e-4, "n {n}: {p:?}");
        }
    }

    #[test]
    fn reference_value_with_regularisation() {
        // x = −1, 1; y = −1, 1: s₁² = 2, W = s/(s² + λs²) · ... = 1/(1 + λ); λ = 1 → W = ½.
        let m = RidgeRegressor::fit(&[-1.0, 1.0], &[-1.0, 1.0], 2, RidgeOptions { regularization: 1.0 }).unwrap();
        assert!((m.weights()[0] - 0.5).abs() < 1e-15 && m.bias()[0].abs() < 1e-15);
    }

    #[test]
    fn underdetermined_gives_the_minimum_norm_fit() {
        // Two samples in 3-D: exact interpolation with W in the span of the centred inputs.
        let x = [0.0, 0.0, 0.0, 1.0, 1.0, 0.0];
        let y = [0.0, 2.0];
        let m = RidgeRegressor::fit(&x, &y, 2, RidgeOptions { regularization: 0.0 }).unwrap();
        assert!((m.predict(&[1.0, 1.0, 0.0])[0] - 2.0).abs() < 1e-12);
        let w = m.weights();
        assert!((w[0] - 1.0).abs() < 1e-12 && (w[1] - 1.0).abs() < 1e-12 && w[2].abs() < 1e-12);
    }

    #[test]
    fn degenerate_and_bad_inputs() {
        let m = RidgeRegressor::fit(&[2.0, 2.0], &[1.0, 3.0], 2, RidgeOptions::default()).unwrap();
        assert!((m.predict(&[5.0])[0] - 2.0).abs() < 1e-15);
        assert!(RidgeRegressor::fit(&[1.0, 2.0, 3.0], &[1.0, 2.0], 2, RidgeOptions::default()).is_err());
        assert!(RidgeRegressor::fit(&[1.0, 2.0], &[1.0, 2.0], 2, RidgeOptions { regularization: -1.0 }).is_err());
    }
}
