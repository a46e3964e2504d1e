//! Kernel canonical correlation analysis (KCCA) regression after Feng, Kim & Yu 2008,
//! "Real-time data driven deformation using kernel canonical correlation analysis", as used
//! by Huang et al. for bone rotations (§6.1.2–6.1.3: `d(c) = M(ξ(c))`, a linear operator on
//! the kernelised input) and for per-vertex displacements (§6.2).
//!
//! # Shapes
//! Training inputs `X`: `n × dx` row-major (e.g. a bone's local control vector, `n` = 2..26
//! examples); outputs `Y`: `n × dy` row-major (e.g. a quaternion `[w, x, y, z]`, `dy = 4`).
//!
//! # Equations
//! 1. Gaussian kernel of Eq. (2), `k(a, b) = exp(−|a − b|² / 2σ²)` with the data-driven width
//!    `σ = width_scale · mean_{i<l} |x_i − x_l|` ([`crate::rbf::kernel_width`]).
//! 2. Centring (precomputed): with `K_il = k(x_i, x_l)`, `k̄_i = mean_l K_il`, `k̄ = mean_i k̄_i`,
//!    the centred kernel vector of any input is `ξ(x)_i = k(x, x_i) − k̄_i − mean_l k(x, x_l) + k̄`
//!    and `K_c = H K H` (`H = I − 11ᵀ/n`) stacks the training `ξ(x_l)`.
//! 3. Kernel-PCA coordinates: `K_c = U Λ Uᵀ`; keep the `r` eigenvalues above `1e-10·λ_max`;
//!    `φ(x) = Λ_r^{−½} U_rᵀ ξ(x)` (`r`), so the training rows are `Φ = U_r Λ_r^{½}` (`n × r`).
//!    In these coordinates regularised KCCA (Hardoon et al. 2004: `αᵀ(K_c² + κ K_c)α`) is linear
//!    CCA with diagonal `C_xx = Λ_r + κ λ_max I`.
//! 4. Output side: `Y_c = Y − 1ȳᵀ`, `C_yy = Y_cᵀY_c + κ μ_y I` (`μ_y` its largest eigenvalue),
//!    `C_xy = Φᵀ Y_c`. Whitened cross-covariance `C_xx^{−½} C_xy C_yy^{−½} = A S Bᵀ` (SVD);
//!    the canonical correlations are `S`, the input canonical directions `W_x = C_xx^{−½} A_d`
//!    (`r × d`, `d ≤ min(r, dy)`), the input canonical coordinates `u(x) = W_xᵀ φ(x)` (`d`).
//!    `C_yy^{−½}` is a pseudo-inverse square root, so rank-deficient `Y` (e.g. a constant
//!    output component) is fine.
//! 5. Regression in canonical space, then back to `Y` (Feng et al. fit `v = Y_c W_y` from `u`
//!    and back-project with `W_y⁻¹`); we fit the composition in one least-squares step,
//!    `G = argmin |U G − Y_c|²` (`d × dy`, `U` the training `u`), which equals Feng et al.'s
//!    when `d = dy` and also covers `d < dy`.
//!
//! The whole predictor is then linear in `ξ(x)`: `y(x) = ȳ + P ξ(x)` with `P = Gᵀ W_xᵀ Λ_r^{−½} U_rᵀ`
//! (`dy × n`), precomposed at training time. A prediction costs `n` kernel evaluations plus one
//! `n × dy` product: `O(n·dx + n·dy)` and no allocation. (`d ≤ dy`, so storing `P` instead of its
//! `n × d` and `d × dy` factors costs at most `n·(dy − d)` extra per call.)
//!
//! With `dy = 1` this reduces to kernel ridge regression with regulariser `κ λ_max`.
//! Degenerate training sets (one sample, identical inputs, constant outputs) give a model
//! that predicts the mean output `ȳ`.

use crate::rbf::{check_non_negative, check_positive, column_means, kernel_matrix, kernel_width, sample_shapes, squared_distance};
use crate::regressor::Regressor;
use crate::{Error, Result};
use nalgebra::{DMatrix, SymmetricEigen};

/// Options of [`KccaRegressor::fit`].
#[derive(Debug, Clone, Copy)]
pub struct KccaOptions {
    /// `σ` as a multiple of the mean pairwise input distance (default 1).
    pub width_scale: f64,
    /// `κ`, relative to the largest eigenvalue of each covariance (default 1e-3).
    pub regularization: f64,
    /// Number of canonical components `d` to keep; `None` (default) keeps all whose
    /// canonical correlation exceeds `1e-8` times the largest.
    pub components: Option<usize>,
}

impl Default for KccaOptions {
    fn default() -> Self {
        Self { width_scale: 1.0, regularization: 1e-3, components: None }
    }
}

/// A fitted kernel CCA regressor; see the module docs for shapes and equations.
#[derive(Debug, Clone)]
pub struct KccaRegressor {
    /// Input dimension `dx`.
    dx: usize,
    /// Output dimension `dy`.
    dy: usize,
    /// Training inputs (kernel centres), `n × dx` row-major.
    centres: Vec<f64>,
    /// `1 / 2σ²`; zero for a constant model.
    inv_two_sigma2: f64,
    /// `Pᵀ`, `n × dy` row-major: row `i` multiplies `k(x, x_i)`.
    projection: Vec<f64>,
    /// `ȳ − P (k̄ − k̄ 1)`, `dy`: the centring terms folded into one offset.
    offset: Vec<f64>,
    /// `P 1 / n`, `dy`: multiplies `Σ_l k(x, x_l)` (zero up to rounding, kept for exactness).
    row_sum_term: Vec<f64>,
    /// Canonical correlations of the kept components, `d`, non-increasing.
    correlations: Vec<f64>,
    /// `σ`; zero for a constant model.
    sigma: f64,
}

impl KccaRegressor {
    /// Fits the model to `n` samples: `x` is `n × dx`, `y` is `n × dy`, both row-major.
    pub fn fit(x: &[f64], y: &[f64], n: usize, options: KccaOptions) -> Result<Self> {
        let (dx, dy) = sample_shapes(x, y, n)?;
        check_positive("KCCA width scale", options.width_scale)?;
        check_non_negative("KCCA regularisation", options.regularization)?;
        if options.components == Some(0) {
            return Err(Error::InvalidInput("KCCA needs at least one canonical component".into()));
        }
        let mean = column_means(y, n, dy);
        let sigma = options.width_scale * kernel_width(x, n, dx);
        let mut model = Self {
            dx,
            dy,
            centres: x.to_vec(),
            inv_two_sigma2: 0.0,
            projection: vec![0.0; n * dy],
            offset: mean.clone(),
            row_sum_term: vec![0.0; dy],
            correlations: Vec::new(),
            sigma: 0.0,
        };
        if n < 2 || sigma <= 0.0 {
            return Ok(model);
        }
        let inv_two_sigma2 = 1.0 / (2.0 * sigma * sigma);
        let kappa = options.regularization;

        // 2. Centring terms and K_c.
        let k = kernel_matrix(x, n, dx, inv_two_sigma2);
        let kbar: Vec<f64> = (0..n).map(|i| k.row(i).mean()).collect();
        let kbar_all = kbar.iter().sum::<f64>() / n as f64;
        let kc = DMatrix::from_fn(n, n, |i, l| k[(i, l)] - kbar[i] - kbar[l] + kbar_all);

        // 3. Kernel-PCA coordinates.
        let eig = SymmetricEigen::new(kc);
        let lam_max = eig.eigenvalues.max();
        if lam_max <= 0.0 {
            return Ok(model);
        }
        let kept: Vec<usize> = (0..n).filter(|&i| eig.eigenvalues[i] > 1e-10 * lam_max).collect();
        let r = kept.len();
        let u_r = DMatrix::from_fn(n, r, |i, c| eig.eigenvectors[(i, kept[c])]);
        let lam: Vec<f64> = kept.iter().map(|&i| eig.eigenvalues[i]).collect();
        let phi = DMatrix::from_fn(n, r, |i, c| u_r[(i, c)] * lam[c].sqrt());

        // 4. Regularised CCA between Φ and Y_c.
        let yc = DMatrix::from_fn(n, dy, |i, c| y[i * dy + c] - mean[c]);
        let cyy = yc.transpose() * &yc;
        let cyy_eig = SymmetricEigen::new(cyy);
        let mu_y = cyy_eig.eigenvalues.max();
        if mu_y <= 0.0 {
            return Ok(model); // constant outputs
        }
        let cyy_inv_sqrt = {
            let mut d = cyy_eig.eigenvalues.clone();
            for v in d.iter_mut() {
                let reg = *v + kappa * mu_y;
                *v = if *v > 1e-12 * mu_y { 1.0 / reg.sqrt() } else { 0.0 };
            }
            &cyy_eig.eigenvectors * DMatrix::from_diagonal(&d) * cyy_eig.eigenvectors.transpose()
        };
        let cxx_inv_sqrt: Vec<f64> = lam.iter().map(|&l| 1.0 / (l + kappa * lam_max).sqrt()).collect();
        let mut whitened = phi.transpose() * &yc * &cyy_inv_sqrt; // r × dy
        for (row, s) in cxx_inv_sqrt.iter().enumerate() {
            whitened.row_mut(row).scale_mut(*s);
        }
        let svd = whitened.svd(true, false);
        let a = svd.u.expect("U requested");
        // nalgebra does not promise sorted singular values: order them, ties by index.
        let mut order: Vec<usize> = (0..svd.singular_values.len()).collect();
        order.sort_by(|&p, &q| svd.singular_values[q].total_cmp(&svd.singular_values[p]).then(p.cmp(&q)));
        let s_max = svd.singular_values[order[0]];
        if s_max <= 0.0 {
            return Ok(model);
        }
        let mut useful: Vec<usize> = order.into_iter().filter(|&c| svd.singular_values[c] > 1e-8 * s_max).collect();
        if let Some(dmax) = options.components {
            useful.truncate(dmax);
        }
        let d = useful.len();
        // W_x = C_xx^{−½} A_d (r × d).
        let wx = DMatrix::from_fn(r, d, |row, c| cxx_inv_sqrt[row] * a[(row, useful[c])]);

        // 5. Output map G from the training canonical coordinates U = Φ W_x.
        let u_train = &phi * &wx; // n × d
        let g = least_squares(&u_train, &yc);

        // P = Gᵀ W_xᵀ Λ_r^{−½} U_rᵀ; store Pᵀ = U_r Λ_r^{−½} W_x G (n × dy).
        let mut left = u_r;
        for (c, &l) in lam.iter().enumerate() {
            left.column_mut(c).scale_mut(1.0 / l.sqrt());
        }
        let pt = left * wx * g; // n × dy
        for i in 0..n {
            for c in 0..dy {
                model.projection[i * dy + c] = pt[(i, c)];
            }
        }
        // y = ȳ + P(k − k̄ − (Σk/n) 1 + k̄ 1) = [ȳ − P k̄ + k̄ P1] + P k − (P1/n) Σk.
        for c in 0..dy {
            let p_kbar: f64 = (0..n).map(|i| pt[(i, c)] * kbar[i]).sum();
            let p_one: f64 = (0..n).map(|i| pt[(i, c)]).sum();
            model.offset[c] = mean[c] - p_kbar + kbar_all * p_one;
            model.row_sum_term[c] = p_one / n as f64;
        }
        model.correlations = useful.iter().map(|&c| svd.singular_values[c]).collect();
        model.inv_two_sigma2 = inv_two_sigma2;
        model.sigma = sigma;
        Ok(model)
    }

    /// Number of training samples `n`.
    pub fn n_samples(&self) -> usize {
        self.centres.len() / self.dx
    }

    /// The kernel width `σ` (zero for a model that predicts a constant).
    pub fn sigma(&self) -> f64 {
        self.sigma
    }

    /// Canonical correlations of the `d` kept components, non-increasing (empty for a
    /// constant model).
    pub fn correlations(&self) -> &[f64] {
        &self.correlations
    }

}

impl KccaRegressor {
    /// The kernel step of [`Self::predict_into`]: `k(x, x_i)` for every centre into `k`
    /// (`n`), returning their sum. Models with the same centres and width (all bones that
    /// share a control set, §6.1.1) share this step; [`Self::predict_from_kernel`] finishes.
    #[track_caller]
    pub fn kernel_into(&self, x: &[f64], k: &mut [f64]) -> f64 {
        assert_eq!(x.len(), self.dx, "KCCA input has the wrong dimension");
        assert_eq!(k.len(), self.n_samples(), "KCCA kernel buffer has the wrong length");
        kernel_of(self.inv_two_sigma2, &self.centres, x, k)
    }

    /// Appends what [`Self::kernel_into`] reads to `buf`, the kernel head
    /// [`Self::kernel_from_head`] reads: `1 / 2σ²`, then the centres (`n × dx`).
    pub fn append_kernel_head(&self, buf: &mut Vec<f64>) {
        buf.push(self.inv_two_sigma2);
        buf.extend_from_slice(&self.centres);
    }

    /// [`Self::kernel_into`] from a kernel head of [`Self::append_kernel_head`] (`x`: `dx`,
    /// `k`: `n`): the same bits.
    #[inline]
    pub fn kernel_from_head(head: &[f64], x: &[f64], k: &mut [f64]) -> f64 {
        assert_eq!(head.len(), 1 + x.len() * k.len(), "KCCA kernel head has the wrong size");
        kernel_of(head[0], &head[1..], x, k)
    }

    /// The linear head of [`Self::predict_into`] given [`Self::kernel_into`]'s output (`k`
    /// and its sum), written to `out` (`dy`). Exactly equal to `predict_into`.
    #[track_caller]
    pub fn predict_from_kernel(&self, k: &[f64], k_sum: f64, out: &mut [f64]) {
        assert_eq!(out.len(), self.dy, "KCCA output buffer has the wrong dimension");
        if self.inv_two_sigma2 == 0.0 {
            out.copy_from_slice(&self.offset);
            return;
        }
        linear_head(&self.offset, &self.row_sum_term, &self.projection, k, k_sum, out);
    }

    /// Appends the data of [`Self::predict_from_kernel`] to `buf`, the head
    /// [`Self::predict_from_head`] reads: the offset and the row-sum term (`dy` each), then
    /// the projection (`n × dy`; none for a constant model, whose row-sum term is zero).
    pub fn append_head(&self, buf: &mut Vec<f64>) {
        buf.extend_from_slice(&self.offset);
        if self.inv_two_sigma2 == 0.0 {
            buf.extend(std::iter::repeat_n(0.0, self.dy));
        } else {
            buf.extend_from_slice(&self.row_sum_term);
            buf.extend_from_slice(&self.projection);
        }
    }

    /// [`Self::predict_from_kernel`] from a head of [`Self::append_head`] (`out`: `dy`), the
    /// same operations in the same order, so the same bits: many models' heads in one
    /// contiguous array are read as one stream.
    #[inline]
    pub fn predict_from_head(head: &[f64], k: &[f64], k_sum: f64, out: &mut [f64]) {
        let (offset, rest) = head.split_at(out.len());
        let (row_sum_term, projection) = rest.split_at(out.len());
        linear_head(offset, row_sum_term, projection, k, k_sum, out);
    }

    /// Whether `other` has the same centres and kernel width, so a kernel vector computed
    /// by one is valid for the other.
    pub fn shares_kernel_with(&self, other: &KccaRegressor) -> bool {
        self.dx == other.dx && self.inv_two_sigma2.to_bits() == other.inv_two_sigma2.to_bits() && self.centres == other.centres
    }
}

/// `k(x, x_i) = exp(−|x − x_i|² · inv_two_sigma2)` for every centre `x_i` (`k.len()` rows of
/// `centres`, each `x.len()` long) into `k`, and their sum; all zero for a constant model
/// (`inv_two_sigma2` zero).
fn kernel_of(inv_two_sigma2: f64, centres: &[f64], x: &[f64], k: &mut [f64]) -> f64 {
    if inv_two_sigma2 == 0.0 {
        k.fill(0.0);
        return 0.0;
    }
    let mut sum = 0.0;
    for (kv, centre) in k.iter_mut().zip(centres.chunks_exact(x.len())) {
        *kv = (-squared_distance(x, centre) * inv_two_sigma2).exp();
        sum += *kv;
    }
    sum
}

/// `out = offset + Σ_i k_i P_i − k_sum · row_sum_term` (`P_i`: row `i` of `projection`,
/// `out.len()` long), in that order: the linear head of [`KccaRegressor::predict_from_kernel`]
/// and [`KccaRegressor::predict_from_head`].
#[inline]
fn linear_head(offset: &[f64], row_sum_term: &[f64], projection: &[f64], k: &[f64], k_sum: f64, out: &mut [f64]) {
    out.copy_from_slice(offset);
    for (&kv, p) in k.iter().zip(projection.chunks_exact(out.len())) {
        for (o, &pc) in out.iter_mut().zip(p) {
            *o += kv * pc;
        }
    }
    for (o, &t) in out.iter_mut().zip(row_sum_term) {
        *o -= t * k_sum;
    }
}

/// `argmin_G |U G − Y|²` (minimum norm) for the small `n × d` `U`, via its SVD.
fn least_squares(u: &DMatrix<f64>, y: &DMatrix<f64>) -> DMatrix<f64> {
    let svd = u.clone().svd(true, true);
    let s_max = svd.singular_values.max();
    let eps = if s_max > 0.0 { 1e-12 * s_max } else { f64::INFINITY };
    svd.solve(y, eps).expect("U and Vᵀ were computed")
}

impl KccaRegressor {
    /// Appends the fitted model to a model file payload.
    pub(crate) fn write(&self, w: &mut crate::model_format::Writer) {
        w.u64(b"KCdx", self.dx as u64);
        w.u64(b"KCdy", self.dy as u64);
        w.f64s(b"KCce", &self.centres);
        w.f64(b"KCis", self.inv_two_sigma2);
        w.f64s(b"KCpr", &self.projection);
        w.f64s(b"KCof", &self.offset);
        w.f64s(b"KCrs", &self.row_sum_term);
        w.f64s(b"KCco", &self.correlations);
        w.f64(b"KCsg", self.sigma);
    }

    /// Reads a model written by [`Self::write`], checking that the shapes agree.
    pub(crate) fn read(r: &mut crate::model_format::Reader) -> Result<Self> {
        let dx = r.usize(b"KCdx")?;
        let dy = r.usize(b"KCdy")?;
        let m = Self {
            dx,
            dy,
            centres: r.f64s(b"KCce")?,
            inv_two_sigma2: r.f64(b"KCis")?,
            projection: r.f64s(b"KCpr")?,
            offset: r.f64s(b"KCof")?,
            row_sum_term: r.f64s(b"KCrs")?,
            correlations: r.f64s(b"KCco")?,
            sigma: r.f64(b"KCsg")?,
        };
        let n = m.centres.len().checked_div(dx).unwrap_or(0);
        if dx == 0 || dy == 0 || m.centres.len() != n * dx || m.projection.len() != n * dy || m.offset.len() != dy || m.row_sum_term.len() != dy {
            return Err(Error::Format("model file: a kernel CCA regressor has inconsistent shapes".into()));
        }
        if m.centres.iter().any(|x| !x.is_finite()) || m.projection.iter().any(|x| !x.is_finite()) || m.offset.iter().any(|x| !x.is_finite()) || m.row_sum_term.iter().any(|x| !x.is_finite()) || !m.inv_two_sigma2.is_finite() {
            return Err(Error::Format("model file: a kernel CCA regressor holds a non-finite value".into()));
        }
        Ok(m)
    }
}

impl Regressor for KccaRegressor {
    fn input_dim(&self) -> usize {
        self.dx
    }

    fn output_dim(&self) -> usize {
        self.dy
    }

    /// Cost `O(n·(dx + dy))`.
    #[track_caller]
    fn predict_into(&self, x: &[f64], out: &mut [f64]) {
        assert_eq!(x.len(), self.dx, "KCCA input has the wrong dimension");
        assert_eq!(out.len(), self.dy, "KCCA output buffer has the wrong dimension");
        out.copy_from_slice(&self.offset);
        if self.inv_two_sigma2 == 0.0 {
            return;
        }
        let mut k_sum = 0.0;
        for (centre, p) in self.centres.chunks_exact(self.dx).zip(self.projection.chunks_exact(self.dy)) {
            let kv = (-squared_distance(x, centre) * self.inv_two_sigma2).exp();
            k_sum += kv;
            for (o, &pc) in out.iter_mut().zip(p) {
                *o += kv * pc;
            }
        }
        for (o, &t) in out.iter_mut().zip(&self.row_sum_term) {
            *o -= t * k_sum;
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

    fn smooth(x: &[f64]) -> [f64; 3] {
        [(1.5 * x[0]).sin() + 0.5 * x[1] * x[1], (x[0] * x[1]).cos(), (-(x[0] * x[0] + x[1] * x[1])).exp()]
    }

    fn rms(model: &dyn Fn(&[f64]) -> Vec<f64>, test: &[[f64; 2]]) -> f64 {
        let mut e = 0.0;
        for q in test {
            let p = model(q);
            let t = smooth(q);
            e += p.iter().zip(t).map(|(a, b)| (a - b) * (a - b)).sum::<f64>();
        }
        (e / test.len() as f64).sqrt()
    }

    #[test]
    fn recovers_a_smooth_function_better_than_the_mean() {
        let mut seed = 11;
        let test: Vec<[f64; 2]> = (0..200).map(|_| [0.8 * lcg(&mut seed), 0.8 * lcg(&mut seed)]).collect();
        for n in 7..=14 {
            let x: Vec<f64> = (0..2 * n).map(|_| lcg(&mut seed)).collect();
            let y: Vec<f64> = x.chunks(2).flat_map(smooth).collect();
            let m = KccaRegressor::fit(&x, &y, n, KccaOptions::default()).unwrap();
            let mean = column_means(&y, n, 3);
            let e_kcca = rms(&|q| m.predict(q), &test);
            let e_mean = rms(&|_| mean.clone(), &test);
            assert!(e_kcca < 0.6 * e_mean, "n {n}: KCCA {e_kcca} vs mean {e_mean}");
        }
    }

    #[test]
    fn reproduces_training_outputs_with_small_regularisation() {
        let mut seed = 3;
        for &(n, dx, dy) in &[(7usize, 2usize, 3usize), (14, 21, 4), (26, 21, 4), (5, 3, 1)] {
            let x: Vec<f64> = (0..n * dx).map(|_| lcg(&mut seed)).collect();
            let y: Vec<f64> = (0..n * dy).map(|_| lcg(&mut seed)).collect();
            let m = KccaRegressor::fit(&x, &y, n, KccaOptions { regularization: 1e-9, ..Default::default() }).unwrap();
            let mut out = vec![0.0; dy];
            for i in 0..n {
                m.predict_into(&x[i * dx..(i + 1) * dx], &mut out);
                for c in 0..dy {
                    assert!((out[c] - y[i * dy + c]).abs() < 1e-5, "n {n} sample {i}: {out:?}");
                }
            }
            assert!(m.correlations().len() <= dy.min(n - 1));
        }
    }

    #[test]
    fn dy_one_matches_kernel_ridge_regression() {
        // With one output KCCA is kernel ridge regression on the centred kernel.
        let mut seed = 5;
        let n = 9;
        let x: Vec<f64> = (0..n * 2).map(|_| lcg(&mut seed)).collect();
        let y: Vec<f64> = x.chunks(2).map(|q| smooth(q)[0]).collect();
        let kappa = 1e-2;
        let m = KccaRegressor::fit(&x, &y, n, KccaOptions { regularization: kappa, ..Default::default() }).unwrap();
        let inv = 1.0 / (2.0 * m.sigma() * m.sigma());
        let k = kernel_matrix(&x, n, 2, inv);
        let h = DMatrix::identity(n, n) - DMatrix::from_element(n, n, 1.0 / n as f64);
        let kc = &h * &k * &h;
        let lam_max = SymmetricEigen::new(kc.clone()).eigenvalues.max();
        let ym = y.iter().sum::<f64>() / n as f64;
        let yc = DMatrix::from_fn(n, 1, |i, _| y[i] - ym);
        let a = (&kc + DMatrix::identity(n, n) * (kappa * lam_max)).lu().solve(&yc).unwrap();
        let fitted = &kc * &a;
        // The final least-squares rescaling makes KCCA = c·KRR with c fit on the training set.
        let c = fitted.dot(&yc) / fitted.dot(&fitted);
        for q in [[0.1, 0.2], [-0.5, 0.7], [0.9, -0.9]] {
            let kx = DMatrix::from_fn(n, 1, |i, _| (-squared_distance(&q, &x[2 * i..2 * i + 2]) * inv).exp());
            let xi = &h * (kx - &k * DMatrix::from_element(n, 1, 1.0 / n as f64));
            let krr = ym + c * xi.dot(&a);
            assert!((m.predict(&q)[0] - krr).abs() < 1e-9, "{} vs {krr}", m.predict(&q)[0]);
        }
    }

    #[test]
    fn degenerate_cases_predict_the_mean() {
        let opts = KccaOptions::default();
        // n = 1.
        let m = KccaRegressor::fit(&[1.0, 2.0], &[0.5, -0.5, 2.0], 1, opts).unwrap();
        assert_eq!(m.predict(&[9.0, 9.0]), vec![0.5, -0.5, 2.0]);
        // Identical inputs.
        let m = KccaRegressor::fit(&[1.0, 2.0, 1.0, 2.0, 1.0, 2.0], &[1.0, 2.0, 6.0], 3, opts).unwrap();
        assert!((m.predict(&[0.0, 0.0])[0] - 3.0).abs() < 1e-15);
        // Constant output.
        let x = [0.0, 1.0, 2.0, 5.0];
        let m = KccaRegressor::fit(&x, &[4.0, 1.0, 4.0, 1.0, 4.0, 1.0, 4.0, 1.0], 4, opts).unwrap();
        for q in [-1.0, 0.5, 3.0, 40.0] {
            let p = m.predict(&[q]);
            assert!((p[0] - 4.0).abs() < 1e-12 && (p[1] - 1.0).abs() < 1e-12, "{p:?}");
        }
        // Rank-deficient Y: one constant and two identical components.
        let y: Vec<f64> = x.iter().flat_map(|&v| [v * v, 7.0, v * v]).collect();
        let m = KccaRegressor::fit(&x, &y, 4, KccaOptions { regularization: 1e-9, ..opts }).unwrap();
        assert_eq!(m.correlations().len(), 1);
        for (i, &v) in x.iter().enumerate() {
            let p = m.predict(&[v]);
            assert!((p[0] - v * v).abs() < 1e-5 && (p[1] - 7.0).abs() < 1e-9 && (p[2] - p[0]).abs() < 1e-9, "{i}: {p:?}");
        }
    }

    #[test]
    fn deterministic_and_component_limit() {
        let mut seed = 19;
        let n = 12;
        let x: Vec<f64> = (0..n * 5).map(|_| lcg(&mut seed)).collect();
        let y: Vec<f64> = (0..n * 4).map(|_| lcg(&mut seed)).collect();
        let a = KccaRegressor::fit(&x, &y, n, KccaOptions::default()).unwrap();
        let b = KccaRegressor::fit(&x, &y, n, KccaOptions::default()).unwrap();
        let q = [0.1, -0.2, 0.3, 0.0, 0.5];
        assert_eq!(a.predict(&q), b.predict(&q));
        let c = KccaRegressor::fit(&x, &y, n, KccaOptions { components: Some(2), ..Default::default() }).unwrap();
        assert_eq!(c.correlations().len(), 2);
        assert!(a.correlations().windows(2).all(|w| w[0] >= w[1]));
    }

    #[test]
    fn bad_shapes_are_errors() {
        let o = KccaOptions::default();
        assert!(matches!(KccaRegressor::fit(&[1.0, 2.0, 3.0], &[1.0, 2.0], 2, o), Err(Error::ShapeMismatch { .. })));
        assert!(matches!(KccaRegressor::fit(&[1.0, 2.0], &[1.0, 2.0, 3.0], 2, o), Err(Error::ShapeMismatch { .. })));
        assert!(KccaRegressor::fit(&[], &[], 0, o).is_err());
        assert!(matches!(KccaRegressor::fit(&[1.0, f64::INFINITY], &[1.0, 2.0], 2, o), Err(Error::NonFinite { .. })));
        assert!(KccaRegressor::fit(&[1.0, 2.0], &[1.0, 2.0], 2, KccaOptions { regularization: -1.0, ..o }).is_err());
        assert!(KccaRegressor::fit(&[1.0, 2.0], &[1.0, 2.0], 2, KccaOptions { components: Some(0), ..o }).is_err());
    }

    #[test]
    #[should_panic(expected = "wrong dimension")]
    fn wrong_query_length_panics() {
        let m = KccaRegressor::fit(&[0.0, 1.0], &[0.0, 1.0], 2, KccaOptions::default()).unwrap();
        m.predict(&[0.0, 1.0]);
    }

    #[test]
    #[ignore]
    fn timing_predict_n14_dx21() {
        let mut seed = 1;
        let (n, dx, dy) = (14, 21, 4);
        let x: Vec<f64> = (0..n * dx).map(|_| lcg(&mut seed)).collect();
        let y: Vec<f64> = (0..n * dy).map(|_| lcg(&mut seed)).collect();
        let t0 = std::time::Instant::now();
        let reps_fit = 1000;
        let mut m = None;
        for _ in 0..reps_fit {
            m = Some(KccaRegressor::fit(&x, &y, n, KccaOptions::default()).unwrap());
        }
        let fit_t = t0.elapsed().as_secs_f64() / reps_fit as f64;
        let m = m.unwrap();
        let q: Vec<f64> = (0..dx).map(|_| lcg(&mut seed)).collect();
        let mut out = vec![0.0; dy];
        let reps = 1_000_000;
        let t0 = std::time::Instant::now();
        let mut acc = 0.0;
        for i in 0..reps {
            let mut qq = [0.0; 21];
            qq.copy_from_slice(&q);
            qq[0] += i as f64 * 1e-9;
            m.predict_into(std::hint::black_box(&qq), &mut out);
            acc += out[0];
        }
        let t = t0.elapsed().as_secs_f64() / reps as f64;
        println!("KCCA n={n} dx={dx} dy={dy}: fit {:.1} µs, predict_into {:.1} ns (acc {acc:.3})", fit_t * 1e6, t * 1e9);
    }

    #[test]
    fn split_prediction_equals_the_direct_one() {
        let n = 9;
        let x: Vec<f64> = (0..n * 3).map(|i| ((i * 7919) % 13) as f64 / 13.0).collect();
        let y: Vec<f64> = (0..n * 4).map(|i| ((i * 104729) % 17) as f64 / 17.0).collect();
        let m = KccaRegressor::fit(&x, &y, n, KccaOptions::default()).unwrap();
        let q = [0.3, 0.1, 0.8];
        let mut k = vec![0.0; n];
        let sum = m.kernel_into(&q, &mut k);
        let (mut a, mut b) = ([0.0; 4], [0.0; 4]);
        m.predict_from_kernel(&k, sum, &mut a);
        m.predict_into(&q, &mut b);
        assert_eq!(a.map(f64::to_bits), b.map(f64::to_bits));
        assert!(m.shares_kernel_with(&m.clone()));
        // The same from the heads, for a fitted and a constant model.
        let constant = KccaRegressor::fit(&vec![0.5; n * 3], &y, n, KccaOptions::default()).unwrap();
        assert_eq!(constant.sigma(), 0.0);
        for m in [&m, &constant] {
            let (mut kernel_head, mut head) = (Vec::new(), Vec::new());
            m.append_kernel_head(&mut kernel_head);
            m.append_head(&mut head);
            let (mut k, mut k2) = (vec![0.0; n], vec![1.0; n]);
            let sum = m.kernel_into(&q, &mut k);
            assert_eq!(KccaRegressor::kernel_from_head(&kernel_head, &q, &mut k2).to_bits(), sum.to_bits());
            assert_eq!(k.iter().map(|v| v.to_bits()).collect::<Vec<_>>(), k2.iter().map(|v| v.to_bits()).collect::<Vec<_>>());
            let (mut a, mut c) = ([0.0; 4], [0.0; 4]);
            m.predict_into(&q, &mut a);
            KccaRegressor::predict_from_head(&head, &k2, sum, &mut c);
            assert_eq!(a.map(f64::to_bits), c.map(f64::to_bits));
        }
    }
}
