//! Kernel CCA for many scalar outputs over one shared input: the per-vertex displacement
//! models of the fine-scale layer (§6.2), where every detailed vertex regresses its one
//! displacement from the same control vector.
//!
//! With a single output (`dy = 1`) the kernel CCA of [`crate::kcca`] has a closed form.
//! In its kernel-PCA coordinates (`K_c = U_r Λ_r U_rᵀ`, `C_xx = Λ_r + κ λ_max I`) the one
//! canonical direction is `W_x ∝ C_xx^{−½} C_xx^{−½} Φᵀ y_c`, and with the least-squares map
//! back to `y` the predictor becomes
//!
//! `y(x) = ȳ + g · ξ(x)ᵀ M y_c`,  `M = U_r (Λ_r + κ λ_max I)^{−1} U_rᵀ` (`n × n`),
//! `g = (f·y_c) / (f·f)`, `f = K_c M y_c` (the fit at the training inputs),
//!
//! i.e. kernel ridge regression on the centred kernel, rescaled by the canonical
//! least-squares gain `g`. Everything but `y_c` and `g` depends only on the shared inputs, so
//! it is fitted once ([`ScalarKcca::fit`]); each output costs one `n × n` product at
//! training ([`ScalarKcca::gain`]) and a frame costs one shared `w(x) = M ξ(x)`
//! ([`ScalarKcca::weights_into`]) plus an `n`-term dot product per output. The test
//! `matches_the_general_kcca` checks this against [`crate::kcca::KccaRegressor`] with `dy = 1`.

use crate::kcca::KccaOptions;
use crate::model_format::{Reader, Writer};
use crate::rbf::{check_non_negative, check_positive, kernel_matrix, kernel_width, squared_distance};
use crate::{Error, Result};
use nalgebra::{DMatrix, DVector, SymmetricEigen};

/// The shared part of `n`-sample scalar kernel CCA over inputs of dimension `dx`.
#[derive(Debug, Clone, PartialEq)]
pub struct ScalarKcca {
    dx: usize,
    n: usize,
    /// Training inputs, `n × dx` row-major.
    centres: Vec<f64>,
    /// `1 / 2σ²`; zero for a constant model (`n < 2` or coincident inputs).
    inv_two_sigma2: f64,
    /// `k̄_i`, the training kernel's row means, `n`.
    kbar: Vec<f64>,
    /// `k̄`, their mean.
    kbar_all: f64,
    /// `M`, `n × n` row-major, symmetric.
    mix: Vec<f64>,
    /// `K_c M`, `n × n` row-major (training only; not stored in files).
    fitted: Vec<f64>,
}

impl ScalarKcca {
    /// Fits the shared part to `n` inputs `x` (`n × dx` row-major).
    pub fn fit(x: &[f64], n: usize, options: &KccaOptions) -> Result<Self> {
        if n == 0 || x.is_empty() || x.len() % n != 0 {
            return Err(Error::ShapeMismatch { what: "scalar KCCA inputs (a non-zero multiple of n)", expected: n.max(1), got: x.len() });
        }
        if let Some(index) = x.iter().position(|v| !v.is_finite()) {
            return Err(Error::NonFinite { what: "scalar KCCA input", index });
        }
        check_positive("KCCA width scale", options.width_scale)?;
        check_non_negative("KCCA regularisation", options.regularization)?;
        let dx = x.len() / n;
        let mut m = Self { dx, n, centres: x.to_vec(), inv_two_sigma2: 0.0, kbar: vec![0.0; n], kbar_all: 0.0, mix: vec![0.0; n * n], fitted: vec![0.0; n * n] };
        let sigma = options.width_scale * kernel_width(x, n, dx);
        if n < 2 || sigma <= 0.0 {
            return Ok(m);
        }
        let inv_two_sigma2 = 1.0 / (2.0 * sigma * sigma);
        let k = kernel_matrix(x, n, dx, inv_two_sigma2);
        let kbar: Vec<f64> = (0..n).map(|i| k.row(i).mean()).collect();
        let kbar_all = kbar.iter().sum::<f64>() / n as f64;
        let kc = DMatrix::from_fn(n, n, |i, l| k[(i, l)] - kbar[i] - kbar[l] + kbar_all);
        let eig = SymmetricEigen::new(kc.clone());
        let lam_max = eig.eigenvalues.max();
        if lam_max <= 0.0 {
            return Ok(m);
        }
        let reg = options.regularization * lam_max;
        let mut mix = DMatrix::zeros(n, n);
        for c in 0..n {
            let l = eig.eigenvalues[c];
            if l > 1e-10 * lam_max {
                let u = eig.eigenvectors.column(c);
                mix += (u * u.transpose()) / (l + reg);
            }
        }
        let fitted = &kc * &mix;
        m.inv_two_sigma2 = inv_two_sigma2;
        m.kbar = kbar;
        m.kbar_all = kbar_all;
        m.mix = (0..n * n).map(|i| mix[(i / n, i % n)]).collect();
        m.fitted = (0..n * n).map(|i| fitted[(i / n, i % n)]).collect();
        Ok(m)
    }

    /// Training samples `n`.
    pub fn n_samples(&self) -> usize {
        self.n
    }

    /// Input dimension `dx`.
    pub fn input_dim(&self) -> usize {
        self.dx
    }

    /// Whether the model predicts the mean whatever the input.
    pub fn is_constant(&self) -> bool {
        self.inv_two_sigma2 == 0.0
    }

    /// The canonical gain `g` of one output given its centred training values `y_c` (`n`):
    /// 0 for a constant output or a constant model.
    #[track_caller]
    pub fn gain(&self, y_c: &[f64]) -> f64 {
        assert_eq!(y_c.len(), self.n, "scalar KCCA: one training value per sample");
        if self.is_constant() {
            return 0.0;
        }
        let n = self.n;
        let (mut ff, mut fy, mut yy) = (0.0, 0.0, 0.0);
        for i in 0..n {
            let f: f64 = (0..n).map(|l| self.fitted[i * n + l] * y_c[l]).sum();
            ff += f * f;
            fy += f * y_c[i];
            yy += y_c[i] * y_c[i];
        }
        if yy <= 0.0 || ff <= 1e-24 * yy { 0.0 } else { fy / ff }
    }

    /// The shared per-frame weights `w(x) = M ξ(x)` (`n`) into `w`, so that an output's
    /// prediction is `ȳ + g · w·y_c`. All zero for a constant model.
    #[track_caller]
    pub fn weights_into(&self, x: &[f64], w: &mut [f64]) {
        assert_eq!(x.len(), self.dx, "scalar KCCA input has the wrong dimension");
        assert_eq!(w.len(), self.n, "scalar KCCA weight buffer has the wrong length");
        if self.is_constant() {
            w.fill(0.0);
            return;
        }
        let n = self.n;
        let k: Vec<f64> = self.centres.chunks_exact(self.dx).map(|c| (-squared_distance(x, c) * self.inv_two_sigma2).exp()).collect();
        let k_mean = k.iter().sum::<f64>() / n as f64;
        let xi: Vec<f64> = (0..n).map(|i| k[i] - self.kbar[i] - k_mean + self.kbar_all).collect();
        let xi = DVector::from_vec(xi);
        for (i, wi) in w.iter_mut().enumerate() {
            *wi = (0..n).map(|l| self.mix[i * n + l] * xi[l]).sum();
        }
    }

    /// Appends the model to a model file payload (`fitted` is training-only).
    pub(crate) fn write(&self, w: &mut Writer) {
        w.u64(b"SKdx", self.dx as u64);
        w.u64(b"SKn ", self.n as u64);
        w.f64s(b"SKce", &self.centres);
        w.f64(b"SKis", self.inv_two_sigma2);
        w.f64s(b"SKkb", &self.kbar);
        w.f64(b"SKka", self.kbar_all);
        w.f64s(b"SKmx", &self.mix);
    }

    /// Reads a model written by [`Self::write`], checking shapes and finiteness.
    pub(crate) fn read(r: &mut Reader) -> Result<Self> {
        let dx = r.usize(b"SKdx")?;
        let n = r.usize(b"SKn ")?;
        let centres = r.f64s(b"SKce")?;
        let inv_two_sigma2 = r.f64(b"SKis")?;
        let kbar = r.f64s(b"SKkb")?;
        let kbar_all = r.f64(b"SKka")?;
        let mix = r.f64s(b"SKmx")?;
        let bad = |what: &str| Error::Format(format!("model file: a displacement regressor has {what}"));
        if dx == 0 || n == 0 || centres.len() != n.checked_mul(dx).ok_or_else(|| bad("impossible shapes"))? || kbar.len() != n || mix.len() != n * n {
            return Err(bad("inconsistent shapes"));
        }
        if centres.iter().chain(&kbar).chain(&mix).any(|x| !x.is_finite()) || !kbar_all.is_finite() || !(inv_two_sigma2 >= 0.0 && inv_two_sigma2.is_finite()) {
            return Err(bad("a non-finite value"));
        }
        Ok(Self { dx, n, centres, inv_two_sigma2, kbar, kbar_all, mix, fitted: Vec::new() })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kcca::KccaRegressor;
    use crate::regressor::Regressor;

    fn lcg(seed: &mut u64) -> f64 {
        *seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((*seed >> 11) as f64) / ((1u64 << 53) as f64) * 2.0 - 1.0
    }

    #[test]
    fn matches_the_general_kcca() {
        let mut seed = 7;
        for &(n, dx) in &[(2usize, 3usize), (5, 2), (14, 60), (26, 9)] {
            let x: Vec<f64> = (0..n * dx).map(|_| lcg(&mut seed)).collect();
            let opts = KccaOptions { width_scale: 2.0, ..KccaOptions::default() };
            let shared = ScalarKcca::fit(&x, n, &opts).unwrap();
            for _ in 0..3 {
                let y: Vec<f64> = (0..n).map(|_| lcg(&mut seed)).collect();
                let mean = y.iter().sum::<f64>() / n as f64;
                let yc: Vec<f64> = y.iter().map(|v| v - mean).collect();
                let g = shared.gain(&yc);
                let general = KccaRegressor::fit(&x, &y, n, opts).unwrap();
                let mut w = vec![0.0; n];
                for _ in 0..4 {
                    let q: Vec<f64> = (0..dx).map(|_| 1.3 * lcg(&mut seed)).collect();
                    shared.weights_into(&q, &mut w);
                    let ours = mean + g * w.iter().zip(&yc).map(|(a, b)| a * b).sum::<f64>();
                    let want = general.predict(&q)[0];
                    assert!((ours - want).abs() < 1e-9 * (1.0 + want.abs()), "n {n} dx {dx}: {ours} vs {want}");
                }
            }
        }
    }

    #[test]
    fn degenerate_inputs_predict_the_mean() {
        let one = ScalarKcca::fit(&[1.0, 2.0], 1, &KccaOptions::default()).unwrap();
        assert!(one.is_constant());
        assert_eq!(one.gain(&[0.0]), 0.0);
        let same = ScalarKcca::fit(&[1.0, 2.0, 1.0, 2.0], 2, &KccaOptions::default()).unwrap();
        let mut w = [9.0; 2];
        same.weights_into(&[0.0, 0.0], &mut w);
        assert_eq!(w, [0.0; 2]);
    }

    #[test]
    fn bad_input_and_round_trip() {
        assert!(ScalarKcca::fit(&[1.0, 2.0, 3.0], 2, &KccaOptions::default()).is_err());
        assert!(matches!(ScalarKcca::fit(&[1.0, f64::NAN], 2, &KccaOptions::default()), Err(Error::NonFinite { .. })));
        let m = ScalarKcca::fit(&[0.0, 1.0, 3.0, 0.5, 2.0, 2.0], 3, &KccaOptions::default()).unwrap();
        let mut w = Writer::new();
        m.write(&mut w);
        let bytes = w.finish();
        let mut r = Reader::new(&bytes).unwrap();
        let back = ScalarKcca::read(&mut r).unwrap();
        r.finish().unwrap();
        let (mut a, mut b) = ([0.0; 3], [0.0; 3]);
        m.weights_into(&[0.2, 0.9], &mut a);
        back.weights_into(&[0.2, 0.9], &mut b);
        assert_eq!(a, b);
    }
}
