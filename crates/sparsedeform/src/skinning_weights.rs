//! Skinning weights fitted over all examples, and linear blend skinning (§6.1, Eq. (1)).
//!
//! Eq. (1): `v = Σ_{j∈B(v)} w_j T_j v_r`. For each vertex the influence set `B(v)` is chosen
//! among the bones of its incident triangles and their neighbouring bones, and the weights
//! minimise the fitting error over every example subject to `w ≥ 0`, `Σ w = 1` (as in
//! James & Twigg 2005). Because the weights sum to one the residual is
//! `Σ_j w_j (T_j v_r − v)`, translation-invariant and well scaled; the sum is a heavily
//! weighted extra row and the non-negative least squares is Lawson–Hanson's active set
//! method on the small normal equations. Then only the `max_influences` largest weights
//! are kept and refitted, and the result renormalised to sum exactly to one.

use crate::abstract_bones::{bone_neighbours, AbstractBones};
use crate::deformation_gradient::validate_example;
use crate::rigid_alignment::{rigid_alignment, AlignOptions, RigidTransform};
use crate::rms_error::rms_error;
use crate::{Error, Result, TriMesh, Vec3};
use nalgebra::{DMatrix, DVector, Vector3};
use rayon::prelude::*;

/// The most influences a vertex may have.
pub const MAX_INFLUENCES: usize = 8;

/// Fitted weights at or below this are dropped (they are round-off of a zero weight).
pub const MIN_WEIGHT: f64 = 1e-9;

/// Options of [`skinning_weights`].
#[derive(Debug, Clone)]
pub struct SkinningOptions {
    /// Influences kept per vertex, `1..=8`; default 4.
    pub max_influences: usize,
    /// Candidate bones considered per vertex (the best single-bone fits among the incident
    /// bones and their neighbours), at least `max_influences`; default 12.
    pub max_candidates: usize,
}

impl Default for SkinningOptions {
    fn default() -> Self {
        Self { max_influences: 4, max_candidates: 12 }
    }
}

/// Sparse skinning weights.
#[derive(Debug, Clone, PartialEq)]
pub struct SkinningWeights {
    /// Per vertex (#V) its influences `(bone, weight)`, at most `max_influences` of them,
    /// weights above [`MIN_WEIGHT`] and summing to 1, sorted by decreasing weight (ties by bone).
    pub influences: Vec<Vec<(usize, f64)>>,
    /// #B: the number of bones the indices refer to.
    pub n_bones: usize,
}

/// Fits skinning weights of `reference`'s vertices to `examples` (#F lists of #V positions)
/// given `bones` (their `transforms` must be #F × #B, one row per example).
pub fn skinning_weights(
    reference: &TriMesh,
    examples: &[Vec<Vec3>],
    bones: &AbstractBones,
    options: &SkinningOptions,
) -> Result<SkinningWeights> {
    let (nv, nb) = (reference.n_vertices(), bones.n_bones);
    if !(1..=MAX_INFLUENCES).contains(&options.max_influences) {
        return Err(Error::InvalidInput(format!(
            "max_influences must be in 1..={MAX_INFLUENCES}, got {}",
            options.max_influences
        )));
    }
    if examples.is_empty() {
        return Err(Error::InvalidInput("skinning weights need at least one example".into()));
    }
    if bones.face_bone.len() != reference.n_faces() {
        return Err(Error::ShapeMismatch { what: "face_bone length", expected: reference.n_faces(), got: bones.face_bone.len() });
    }
    if let Some(&b) = bones.face_bone.iter().find(|&&b| b >= nb) {
        return Err(Error::IndexOutOfRange { what: "bone of a face", index: b, len: nb });
    }
    if bones.transforms.len() != examples.len() {
        return Err(Error::ShapeMismatch { what: "bone transform rows (examples)", expected: examples.len(), got: bones.transforms.len() });
    }
    for (f, row) in bones.transforms.iter().enumerate() {
        if row.len() != nb {
            return Err(Error::ShapeMismatch { what: "bone transforms per example", expected: nb, got: row.len() });
        }
        let finite = |t: &RigidTransform| t.rotation.iter().chain(t.translation.iter()).all(|x| x.is_finite()) && t.scale.is_finite();
        if !row.iter().all(finite) {
            return Err(Error::NonFinite { what: "bone transform of example", index: f });
        }
    }
    for ex in examples {
        validate_example(reference, ex)?;
    }
    let n_cand = options.max_candidates.max(options.max_influences);
    let nbrs = bone_neighbours(&reference.face_neighbours(), &bones.face_bone, nb);
    let mut vertex_bones: Vec<Vec<usize>> = vec![Vec::new(); nv];
    for (t, &b) in reference.faces().iter().zip(&bones.face_bone) {
        for &v in t {
            vertex_bones[v].push(b);
        }
    }
    let rest = reference.vertices();
    let influences = (0..nv)
        .into_par_iter()
        .map(|v| {
            let mut cand = vertex_bones[v].clone();
            for &b in &vertex_bones[v] {
                cand.extend_from_slice(&nbrs[b]);
            }
            cand.sort_unstable();
            cand.dedup();
            if cand.is_empty() {
                // A vertex of no triangle: let every bone compete.
                cand = (0..nb).collect();
            }
            // Columns c_j = T_j v_r − v over all examples (3F each).
            let column = |b: usize| -> Vec<f64> {
                examples
                    .iter()
                    .zip(&bones.transforms)
                    .flat_map(|(ex, tr)| {
                        let d = Vector3::from(tr[b].apply(rest[v])) - Vector3::from(ex[v]);
                        [d.x, d.y, d.z]
                    })
                    .collect()
            };
            let mut cols: Vec<(f64, usize, Vec<f64>)> = cand
                .into_iter()
                .map(|b| {
                    let c = column(b);
                    (c.iter().map(|x| x * x).sum(), b, c)
                })
                .collect();
            cols.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            cols.truncate(n_cand);
            let w = constrained_fit(&cols.iter().map(|c| c.2.as_slice()).collect::<Vec<_>>());
            // Keep the largest, refit on those alone; weights under 1e-9 are round-off.
            let mut order: Vec<usize> = (0..w.len()).filter(|&i| w[i] > MIN_WEIGHT).collect();
            order.sort_by(|&a, &b| w[b].total_cmp(&w[a]).then(a.cmp(&b)));
            order.truncate(options.max_influences);
            if order.is_empty() {
                order.push(0);
            }
            let w2 = constrained_fit(&order.iter().map(|&i| cols[i].2.as_slice()).collect::<Vec<_>>());
            let mut out: Vec<(usize, f64)> = order.iter().zip(w2.iter()).filter(|(_, &x)| x > MIN_WEIGHT).map(|(&i, &x)| (cols[i].1, x)).collect();
            let sum: f64 = out.iter().map(|x| x.1).sum();
            if !(sum > 0.0 && sum.is_finite()) {
                out = vec![(cols[order[0]].1, 1.0)];
            } else {
                out.iter_mut().for_each(|x| x.1 /= sum);
            }
            out.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
            out
        })
        .collect();
    Ok(SkinningWeights { influences, n_bones: nb })
}

/// `argmin |C w|² + λ²(Σw − 1)²` over `w ≥ 0` for columns `cols` (m of them, equal length),
/// with λ² a million times the mean squared column norm: the sum-to-one row dominates.
fn constrained_fit(cols: &[&[f64]]) -> DVector<f64> {
    let m = cols.len();
    let mut g = DMatrix::<f64>::zeros(m, m);
    for i in 0..m {
        for j in 0..=i {
            let d: f64 = cols[i].iter().zip(cols[j]).map(|(a, b)| a * b).sum();
            g[(i, j)] = d;
            g[(j, i)] = d;
        }
    }
    let mean = g.trace() / m as f64;
    // A floor for a vertex that every bone fits exactly (then any convex weights do).
    let lambda2 = 1e6 * mean.max(1e-300) + 1e-200;
    g.add_scalar_mut(lambda2);
    for i in 0..m {
        g[(i, i)] += 1e-12 * mean + 1e-300;
    }
    nnls_gram(&g, &DVector::from_element(m, lambda2))
}

/// Lawson–Hanson active-set non-negative least squares in normal-equation form:
/// `argmin_{x ≥ 0} ½ xᵀ G x − bᵀ x` for a symmetric positive (semi-)definite `G` (m × m).
fn nnls_gram(g: &DMatrix<f64>, b: &DVector<f64>) -> DVector<f64> {
    let m = b.len();
    let mut x = DVector::<f64>::zeros(m);
    let mut passive = vec![false; m];
    let tol = 1e-13 * b.amax().max(g.amax());
    for _ in 0..3 * m + 3 {
        let grad = b - g * &x;
        let Some(j) = (0..m).filter(|&i| !passive[i] && grad[i] > tol).max_by(|&a, &c| grad[a].total_cmp(&grad[c]).then(c.cmp(&a)))
        else {
            break;
        };
        passive[j] = true;
        for _ in 0..3 * m + 3 {
            let p: Vec<usize> = (0..m).filter(|&i| passive[i]).collect();
            let z = solve_subset(g, b, &p);
            if z.iter().all(|&zi| zi > 0.0) {
                x.fill(0.0);
                for (k, &i) in p.iter().enumerate() {
                    x[i] = z[k];
                }
                break;
            }
            // Step towards z until the first passive variable hits zero.
            let mut alpha = 1.0f64;
            for (k, &i) in p.iter().enumerate() {
                if z[k] <= 0.0 {
                    alpha = alpha.min(x[i] / (x[i] - z[k]));
                }
            }
            for (k, &i) in p.iter().enumerate() {
                x[i] += alpha * (z[k] - x[i]);
                if x[i] <= 1e-15 {
                    x[i] = 0.0;
                    passive[i] = false;
                }
            }
        }
    }
    x
}

/// Solves `G_PP z = b_P` (Cholesky; a pseudo-inverse if `G_PP` is singular).
fn solve_subset(g: &DMatrix<f64>, b: &DVector<f64>, p: &[usize]) -> DVector<f64> {
    let gp = DMatrix::from_fn(p.len(), p.len(), |r, c| g[(p[r], p[c])]);
    let bp = DVector::from_fn(p.len(), |r, _| b[p[r]]);
    match gp.clone().cholesky() {
        Some(ch) => ch.solve(&bp),
        None => gp.svd(true, true).solve(&bp, 1e-14).expect("requested U and Vᵀ"),
    }
}

/// Refits every bone transform to `examples` given fixed `weights` (block coordinate
/// descent, as in Le & Deng's Dem-Bones): for bone `j` in example `f` the exact minimiser of
/// `Σ_v |Σ_k w_vk T_k v_r − v|²` over rigid `T_j`, the others fixed, is the rigid alignment of
/// `v_r` onto `(v − Σ_{k≠j} w_vk T_k v_r) / w_vj` with weights `w_vj²`. One sweep visits the
/// bones in order (Gauss–Seidel), so the LBS error never grows; examples run in parallel.
/// `transforms`: #F × #B, updated in place; a bone whose influenced vertices cannot fix a
/// rotation keeps its transform. Alternating this with [`skinning_weights`] improves the fit.
pub fn refit_bone_transforms(
    reference: &TriMesh,
    examples: &[Vec<Vec3>],
    weights: &SkinningWeights,
    transforms: &mut [Vec<RigidTransform>],
    sweeps: usize,
) -> Result<()> {
    let nb = weights.n_bones;
    if transforms.len() != examples.len() {
        return Err(Error::ShapeMismatch { what: "bone transform rows (examples)", expected: examples.len(), got: transforms.len() });
    }
    if weights.influences.len() != reference.n_vertices() {
        return Err(Error::ShapeMismatch { what: "weights vertex count", expected: reference.n_vertices(), got: weights.influences.len() });
    }
    for (ex, tr) in examples.iter().zip(transforms.iter()) {
        validate_example(reference, ex)?;
        if tr.len() != nb {
            return Err(Error::ShapeMismatch { what: "bone transforms per example", expected: nb, got: tr.len() });
        }
    }
    if let Some(&(b, _)) = weights.influences.iter().flatten().find(|x| x.0 >= nb) {
        return Err(Error::IndexOutOfRange { what: "influence bone", index: b, len: nb });
    }
    // The vertices each bone influences, with the weight.
    let mut members: Vec<Vec<(usize, f64)>> = vec![Vec::new(); nb];
    for (v, inf) in weights.influences.iter().enumerate() {
        for &(b, w) in inf {
            members[b].push((v, w));
        }
    }
    let rest = reference.vertices();
    transforms.par_iter_mut().zip(examples).for_each(|(tr, ex)| {
        // Current LBS prediction, updated as bones change.
        let mut pred: Vec<Vector3<f64>> = lbs(rest, weights, tr).into_iter().map(Vector3::from).collect();
        for _ in 0..sweeps {
            for (j, mem) in members.iter().enumerate() {
                if mem.len() < 3 {
                    continue;
                }
                let src: Vec<Vec3> = mem.iter().map(|&(v, _)| rest[v]).collect();
                let dst: Vec<Vec3> = mem
                    .iter()
                    .map(|&(v, w)| {
                        let own = w * Vector3::from(tr[j].apply(rest[v]));
                        ((Vector3::from(ex[v]) - (pred[v] - own)) / w).into()
                    })
                    .collect();
                let w2: Vec<f64> = mem.iter().map(|&(_, w)| w * w).collect();
                let opts = AlignOptions { weights: Some(&w2), ..Default::default() };
                if let Ok(t) = rigid_alignment(&src, &dst, &opts) {
                    for &(v, w) in mem {
                        pred[v] += w * (Vector3::from(t.apply(rest[v])) - Vector3::from(tr[j].apply(rest[v])));
                    }
                    tr[j] = t;
                }
            }
        }
    });
    Ok(())
}

/// Linear blend skinning, Eq. (1): `v_i = Σ_j w_ij T_j v_r,i` for every vertex (#V).
///
/// `rest`: #V positions; `transforms`: #B bone transforms `posed_from_rest`.
/// Panics if `rest` and `weights` disagree on #V or on #B (a caller bug).
#[track_caller]
pub fn lbs(rest: &[Vec3], weights: &SkinningWeights, transforms: &[RigidTransform]) -> Vec<Vec3> {
    assert_eq!(rest.len(), weights.influences.len(), "lbs: vertex count of rest and weights");
    assert_eq!(transforms.len(), weights.n_bones, "lbs: one transform per bone");
    rest.par_iter()
        .zip(&weights.influences)
        .map(|(&q, inf)| {
            inf.iter()
                .fold(Vector3::zeros(), |acc, &(b, w)| acc + w * Vector3::from(transforms[b].apply(q)))
                .into()
        })
        .collect()
}

/// [`lbs`] for per-frame use: the weights as one compact CSR (32-bit bone indices, no
/// per-vertex allocation to chase), built once per model. Each vertex blends its bones'
/// `[s R | t]` (3 × 4) and applies the blend once: `v_i = (Σ_j w_ij [s_j R_j | t_j]) v_r,i`,
/// Eq. (1) regrouped (equal to [`lbs`] up to rounding).
#[derive(Debug, Clone)]
pub struct LbsOperator {
    /// Vertex `i`'s influences are `bone[offsets[i]..offsets[i + 1]]`, `weight[..]`, #V rows.
    offsets: Vec<u32>,
    bone: Vec<u32>,
    weight: Vec<f64>,
    n_bones: usize,
}

impl LbsOperator {
    /// For `weights` (#V rows over #B bones; fewer than 2³² influences in all).
    pub fn new(weights: &SkinningWeights) -> Result<Self> {
        let total: usize = weights.influences.iter().map(|r| r.len()).sum();
        if total >= u32::MAX as usize || weights.n_bones >= u32::MAX as usize {
            return Err(Error::InvalidInput(format!("{total} skinning influences over {} bones are too many", weights.n_bones)));
        }
        let mut offsets = Vec::with_capacity(weights.influences.len() + 1);
        offsets.push(0u32);
        let (mut bone, mut weight) = (Vec::with_capacity(total), Vec::with_capacity(total));
        for row in &weights.influences {
            for &(b, w) in row {
                if b >= weights.n_bones {
                    return Err(Error::IndexOutOfRange { what: "bone (in LBS weights)", index: b, len: weights.n_bones });
                }
                bone.push(b as u32);
                weight.push(w);
            }
            offsets.push(bone.len() as u32);
        }
        Ok(Self { offsets, bone, weight, n_bones: weights.n_bones })
    }

    /// #V.
    pub fn n_vertices(&self) -> usize {
        self.offsets.len() - 1
    }

    /// #B.
    pub fn n_bones(&self) -> usize {
        self.n_bones
    }

    /// The operator as CSR rows, for clients that skin elsewhere (the viewer's GPU path):
    /// vertex `i`'s influences are `bones[offsets[i]..offsets[i + 1]]` with the same range
    /// of `weights` (#V + 1 offsets; every bone index below [`Self::n_bones`]).
    pub fn csr(&self) -> (&[u32], &[u32], &[f64]) {
        (&self.offsets, &self.bone, &self.weight)
    }

    /// The skinned positions of `rest` (#V) under `transforms` (#B `posed_from_rest`).
    #[track_caller]
    pub fn apply(&self, rest: &[Vec3], transforms: &[RigidTransform]) -> Vec<Vec3> {
        let mut out = vec![[0.0; 3]; rest.len()];
        self.apply_into(rest, transforms, &mut out);
        out
    }

    /// [`Self::apply`] into `out` (#V, e.g. the caller's array).
    #[track_caller]
    pub fn apply_into(&self, rest: &[Vec3], transforms: &[RigidTransform], out: &mut [Vec3]) {
        assert_eq!(rest.len(), self.n_vertices(), "lbs: vertex count of rest and weights");
        assert_eq!(out.len(), self.n_vertices(), "lbs: output length");
        assert_eq!(transforms.len(), self.n_bones, "lbs: one transform per bone");
        // Row-major [s R | t] of every bone.
        let m: Vec<[f64; 12]> = transforms
            .iter()
            .map(|t| {
                let r = t.rotation * t.scale;
                let v = t.translation;
                [r[(0, 0)], r[(0, 1)], r[(0, 2)], v.x, r[(1, 0)], r[(1, 1)], r[(1, 2)], v.y, r[(2, 0)], r[(2, 1)], r[(2, 2)], v.z]
            })
            .collect();
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            // Column-major, one register a column: `[s R | t]`'s columns `(x, y, z, 0)`.
            let columns: Vec<[f64; 16]> = m.iter().map(|a| [a[0], a[4], a[8], 0.0, a[1], a[5], a[9], 0.0, a[2], a[6], a[10], 0.0, a[3], a[7], a[11], 0.0]).collect();
            out.par_chunks_mut(4096).enumerate().for_each(|(chunk, out)| {
                // SAFETY: the running CPU supports AVX2 and FMA, checked just above.
                unsafe { self.rows_into_fma(chunk * 4096, rest, &columns, out) }
            });
            return;
        }
        out.par_chunks_mut(4096).enumerate().for_each(|(chunk, out)| {
            #[cfg(target_arch = "x86_64")]
            if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: the running CPU supports AVX2, checked just above.
                return unsafe { self.rows_into_avx2(chunk * 4096, rest, &m, out) };
            }
            self.rows_into(chunk * 4096, rest, &m, out)
        });
    }

    /// Vertices `first..first + out.len()` with each bone's `[s R | t]` as four column
    /// registers (`columns`, #B × 16): four fused multiply-adds a bone, then `p = c₀ x + c₁ y
    /// + c₂ z + c₃` in one register (a rounding difference from [`Self::rows_into`]).
    ///
    /// # Safety
    /// The running CPU must support AVX2 and FMA.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn rows_into_fma(&self, first: usize, rest: &[Vec3], columns: &[[f64; 16]], out: &mut [Vec3]) {
        use std::arch::x86_64::*;
        assert!(first + out.len() < self.offsets.len() && columns.len() == self.n_bones, "lbs rows");
        let o_ptr = out.as_mut_ptr() as *mut f64;
        for i in 0..out.len() {
            let v = first + i;
            let r = self.offsets[v] as usize..self.offsets[v + 1] as usize;
            let mut c = [_mm256_setzero_pd(); 4];
            for (&b, &w) in self.bone[r.clone()].iter().zip(&self.weight[r]) {
                // SAFETY: every bone index is below #B (checked in `new`), 16 f64 a bone.
                let p = unsafe { columns.as_ptr().add(b as usize) } as *const f64;
                let w = _mm256_set1_pd(w);
                for (k, ck) in c.iter_mut().enumerate() {
                    *ck = _mm256_fmadd_pd(w, unsafe { _mm256_loadu_pd(p.add(4 * k)) }, *ck);
                }
            }
            let q = rest[v];
            let o = _mm256_fmadd_pd(c[0], _mm256_set1_pd(q[0]), _mm256_fmadd_pd(c[1], _mm256_set1_pd(q[1]), _mm256_fmadd_pd(c[2], _mm256_set1_pd(q[2]), c[3])));
            // SAFETY: vertex `i` of `out`, three f64.
            unsafe {
                _mm_storeu_pd(o_ptr.add(3 * i), _mm256_castpd256_pd128(o));
                _mm_store_sd(o_ptr.add(3 * i + 2), _mm256_extractf128_pd::<1>(o));
            }
        }
    }

    /// # Safety
    /// The running CPU must support AVX2.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn rows_into_avx2(&self, first: usize, rest: &[Vec3], m: &[[f64; 12]], out: &mut [Vec3]) {
        self.rows_into(first, rest, m, out)
    }

    /// Vertices `first..first + out.len()` (the same code for every target: the AVX2 build
    /// only widens the registers, nothing is fused, the bits are the same).
    #[inline(always)]
    fn rows_into(&self, first: usize, rest: &[Vec3], m: &[[f64; 12]], out: &mut [Vec3]) {
        {
            for (i, o) in out.iter_mut().enumerate() {
                let v = first + i;
                let r = self.offsets[v] as usize..self.offsets[v + 1] as usize;
                let mut a = [0.0; 12];
                for (&b, &w) in self.bone[r.clone()].iter().zip(&self.weight[r]) {
                    let mb = &m[b as usize];
                    for k in 0..12 {
                        a[k] += w * mb[k];
                    }
                }
                let q = rest[v];
                *o = [
                    a[0] * q[0] + a[1] * q[1] + a[2] * q[2] + a[3],
                    a[4] * q[0] + a[5] * q[1] + a[6] * q[2] + a[7],
                    a[8] * q[0] + a[9] * q[1] + a[10] * q[2] + a[11],
                ];
            }
        }
    }
}

/// The LBS fitting error of every example (#F): the RMS vertex distance between
/// `lbs(reference, weights, transforms[f])` and `examples[f]`, over the largest side of
/// `reference`'s bounding box (crate::rms_error, the paper's Table 2 measure).
pub fn lbs_errors(
    reference: &TriMesh,
    weights: &SkinningWeights,
    transforms: &[Vec<RigidTransform>],
    examples: &[Vec<Vec3>],
) -> Result<Vec<f64>> {
    if transforms.len() != examples.len() {
        return Err(Error::ShapeMismatch { what: "bone transform rows (examples)", expected: examples.len(), got: transforms.len() });
    }
    if weights.influences.len() != reference.n_vertices() {
        return Err(Error::ShapeMismatch { what: "weights vertex count", expected: reference.n_vertices(), got: weights.influences.len() });
    }
    examples
        .iter()
        .zip(transforms)
        .map(|(ex, tr)| {
            validate_example(reference, ex)?;
            if tr.len() != weights.n_bones {
                return Err(Error::ShapeMismatch { what: "bone transforms per example", expected: weights.n_bones, got: tr.len() });
            }
            rms_error(&lbs(reference.vertices(), weights, tr), ex, reference.vertices())
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::abstract_bones::tests::{bend, tube};
    use crate::abstract_bones::{abstract_bones, BoneOptions};
    use nalgebra::{Rotation3, Unit};

    /// Deterministic uniform numbers in [-0.5, 0.5) (xorshift).
    fn rng(seed: u64) -> impl FnMut() -> f64 {
        let mut s = seed.wrapping_mul(0x9E3779B97F4A7C15) | 1;
        move || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        }
    }

    fn random_transform(next: &mut impl FnMut() -> f64) -> RigidTransform {
        let axis = Unit::new_normalize(Vector3::new(next(), next(), next() + 0.1));
        RigidTransform {
            rotation: *Rotation3::from_axis_angle(&axis, 2.0 * next()).matrix(),
            translation: Vector3::new(next(), next(), next()),
            scale: 1.0,
        }
    }

    fn check_invariants(w: &SkinningWeights, max_influences: usize) {
        for inf in &w.influences {
            assert!(!inf.is_empty() && inf.len() <= max_influences);
            assert!(inf.iter().all(|&(b, x)| x > 0.0 && b < w.n_bones));
            assert!((inf.iter().map(|x| x.1).sum::<f64>() - 1.0).abs() < 1e-12);
        }
    }

    /// A tube of 4 bones along x with known hat-function weights (≤ 2 per vertex, between
    /// neighbouring bones) and random bone motions: examples generated exactly by Eq. (1).
    fn known_lbs(n_examples: usize) -> (TriMesh, AbstractBones, SkinningWeights, Vec<Vec<Vec3>>) {
        let mesh = tube(16, 8, 4.0);
        let face_bone: Vec<usize> = mesh
            .faces()
            .iter()
            .map(|t| ((t.iter().map(|&i| mesh.vertices()[i][0]).sum::<f64>() / 3.0) as usize).min(3))
            .collect();
        let influences = mesh
            .vertices()
            .iter()
            .map(|q| {
                let mut inf: Vec<(usize, f64)> =
                    (0..4).map(|j| (j, (1.0 - (q[0] - (j as f64 + 0.5)).abs()).max(0.0))).filter(|x| x.1 > 0.0).collect();
                if inf.is_empty() {
                    inf.push((if q[0] < 1.0 { 0 } else { 3 }, 1.0));
                }
                let s: f64 = inf.iter().map(|x| x.1).sum();
                inf.iter_mut().for_each(|x| x.1 /= s);
                inf
            })
            .collect();
        let truth = SkinningWeights { influences, n_bones: 4 };
        let mut next = rng(5);
        let transforms: Vec<Vec<RigidTransform>> = (0..n_examples).map(|_| (0..4).map(|_| random_transform(&mut next)).collect()).collect();
        let examples = transforms.iter().map(|tr| lbs(mesh.vertices(), &truth, tr)).collect();
        let bones = AbstractBones { face_bone, n_bones: 4, transforms };
        (mesh, bones, truth, examples)
    }

    #[test]
    fn reproduces_examples_made_by_lbs() {
        let (mesh, bones, truth, examples) = known_lbs(5);
        for max_influences in [2, 4, 8] {
            let w = skinning_weights(&mesh, &examples, &bones, &SkinningOptions { max_influences, ..Default::default() }).unwrap();
            check_invariants(&w, max_influences);
            for (got, want) in w.influences.iter().zip(&truth.influences) {
                assert_eq!(got.len(), want.len(), "{got:?} vs {want:?}");
                for &(b, x) in want {
                    let g = got.iter().find(|y| y.0 == b).expect("the true bone").1;
                    assert!((g - x).abs() < 1e-6, "{g} vs {x}");
                }
            }
            for e in lbs_errors(&mesh, &w, &bones.transforms, &examples).unwrap() {
                assert!(e < 1e-7, "{e}");
            }
            // Identity transforms give the rest pose.
            let rest = lbs(mesh.vertices(), &w, &vec![RigidTransform::identity(); 4]);
            for (a, b) in rest.iter().zip(mesh.vertices()) {
                assert!((0..3).all(|k| (a[k] - b[k]).abs() < 1e-14));
            }
        }
    }

    #[test]
    fn lbs_operator_equals_lbs() {
        // Far from the origin and scaled, so that a regrouping that lost translation
        // invariance would show.
        let (mesh, bones, truth, _) = known_lbs(3);
        let rest: Vec<Vec3> = mesh.vertices().iter().map(|q| [q[0] + 500.0, q[1] - 300.0, q[2] + 40.0]).collect();
        let op = LbsOperator::new(&truth).unwrap();
        let (lo, hi) = crate::mesh::bounding_box(&rest);
        let side = (0..3).map(|k| hi[k] - lo[k]).fold(0.0, f64::max);
        for tr in &bones.transforms {
            let tr: Vec<RigidTransform> = tr.iter().map(|t| RigidTransform { scale: 1.3, ..*t }).collect();
            // The dispatched build (column registers with FMA where the CPU has them) and the
            // plain rows.
            let mut plain = vec![[0.0; 3]; rest.len()];
            let m: Vec<[f64; 12]> = tr
                .iter()
                .map(|t| {
                    let r = t.rotation * t.scale;
                    [r[(0, 0)], r[(0, 1)], r[(0, 2)], t.translation.x, r[(1, 0)], r[(1, 1)], r[(1, 2)], t.translation.y, r[(2, 0)], r[(2, 1)], r[(2, 2)], t.translation.z]
                })
                .collect();
            op.rows_into(0, &rest, &m, &mut plain);
            let want = lbs(&rest, &truth, &tr);
            for got in [op.apply(&rest, &tr), plain] {
                for (a, b) in got.iter().zip(&want) {
                    assert!((0..3).all(|k| (a[k] - b[k]).abs() < 1e-12 * side), "{a:?} vs {b:?}");
                }
            }
        }
        let bad = SkinningWeights { influences: vec![vec![(4, 1.0)]], n_bones: 4 };
        assert!(matches!(LbsOperator::new(&bad), Err(Error::IndexOutOfRange { .. })));
    }

    #[test]
    fn fits_a_bent_tube_with_abstract_bones() {
        let mesh = tube(24, 12, 4.0);
        let examples: Vec<Vec<Vec3>> =
            [0.7, -0.5, 1.1, 0.2].iter().map(|&a| bend(&mesh, 2.0, a, &RigidTransform::identity())).collect();
        let bones = abstract_bones(&mesh, &examples, &BoneOptions { n_bones: Some(12), ..Default::default() }).unwrap();
        let mut last = f64::INFINITY;
        for max_influences in [1, 2, 4] {
            let w = skinning_weights(&mesh, &examples, &bones, &SkinningOptions { max_influences, ..Default::default() }).unwrap();
            check_invariants(&w, max_influences);
            let e = lbs_errors(&mesh, &w, &bones.transforms, &examples).unwrap();
            let worst = e.iter().cloned().fold(0.0, f64::max);
            assert!(worst <= last + 1e-12, "{max_influences}: {worst} > {last}");
            assert!(worst < 0.02, "{worst}");
            last = worst;
        }
        let a = skinning_weights(&mesh, &examples, &bones, &SkinningOptions::default()).unwrap();
        assert_eq!(a, skinning_weights(&mesh, &examples, &bones, &SkinningOptions::default()).unwrap());
    }

    #[test]
    fn refitting_transforms_never_increases_the_error() {
        // Known weights, perturbed transforms: each sweep lowers the error towards zero.
        let (mesh, bones, truth, examples) = known_lbs(4);
        let mut next = rng(21);
        let mut tr = bones.transforms.clone();
        for row in &mut tr {
            for t in row.iter_mut() {
                t.translation += Vector3::new(next(), next(), next()) * 0.2;
            }
        }
        let worst = |tr: &[Vec<RigidTransform>]| lbs_errors(&mesh, &truth, tr, &examples).unwrap().into_iter().fold(0.0, f64::max);
        let mut last = worst(&tr);
        for _ in 0..5 {
            refit_bone_transforms(&mesh, &examples, &truth, &mut tr, 1).unwrap();
            let e = worst(&tr);
            assert!(e <= last * (1.0 + 1e-9), "{e} > {last}");
            last = e;
        }
        assert!(last < 1e-3, "{last}");
        assert!(refit_bone_transforms(&mesh, &examples[..1], &truth, &mut tr, 1).is_err());
    }

    #[test]
    fn a_vertex_of_no_triangle_follows_its_best_bone() {
        let (mesh, bones, _, examples) = known_lbs(3);
        let mut v = mesh.vertices().to_vec();
        v.push([3.5, 2.0, 0.0]);
        let lone = TriMesh::new(v, mesh.faces().to_vec()).unwrap();
        let ex: Vec<Vec<Vec3>> = examples
            .iter()
            .zip(&bones.transforms)
            .map(|(e, tr)| e.iter().cloned().chain([tr[3].apply([3.5, 2.0, 0.0])]).collect())
            .collect();
        let w = skinning_weights(&lone, &ex, &bones, &SkinningOptions::default()).unwrap();
        assert_eq!(w.influences[lone.n_vertices() - 1], vec![(3, 1.0)]);
    }

    #[test]
    fn nnls_matches_known_solutions() {
        // G = 2I, b = (1, −1): the unconstrained optimum (0.5, −0.5) is infeasible; the answer is (0.5, 0).
        let g = DMatrix::from_row_slice(2, 2, &[2.0, 0.0, 0.0, 2.0]);
        let x = nnls_gram(&g, &DVector::from_vec(vec![1.0, -1.0]));
        assert!((x[0] - 0.5).abs() < 1e-15 && x[1] == 0.0);
        // Correlated columns: min |x1 a1 + x2 a2 − y|² with the interior optimum positive.
        let g = DMatrix::from_row_slice(2, 2, &[2.0, 1.0, 1.0, 2.0]);
        let x = nnls_gram(&g, &DVector::from_vec(vec![3.0, 3.0]));
        assert!((x[0] - 1.0).abs() < 1e-12 && (x[1] - 1.0).abs() < 1e-12);
    }

    #[test]
    fn rejects_bad_input() {
        let (mesh, bones, _, examples) = known_lbs(3);
        for max_influences in [0, 9] {
            let e = skinning_weights(&mesh, &examples, &bones, &SkinningOptions { max_influences, ..Default::default() }).unwrap_err();
            assert!(e.to_string().contains("max_influences"), "{e}");
        }
        assert!(skinning_weights(&mesh, &examples[..2], &bones, &SkinningOptions::default()).is_err());
        assert!(skinning_weights(&mesh, &[], &bones, &SkinningOptions::default()).is_err());
        let mut nan = examples.clone();
        nan[1][4][2] = f64::NAN;
        assert!(matches!(skinning_weights(&mesh, &nan, &bones, &SkinningOptions::default()), Err(Error::NonFinite { .. })));
        let mut bad = bones.clone();
        bad.face_bone[0] = 7;
        assert!(matches!(skinning_weights(&mesh, &examples, &bad, &SkinningOptions::default()), Err(Error::IndexOutOfRange { .. })));
        let mut bad = bones.clone();
        bad.transforms[0][1].translation.x = f64::INFINITY;
        assert!(matches!(skinning_weights(&mesh, &examples, &bad, &SkinningOptions::default()), Err(Error::NonFinite { .. })));
    }

    /// Training-time scale check: `cargo test --release -p sparsedeform skinning_timing -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn skinning_timing() {
        use std::time::Instant;
        // 20 000 triangles / 10 050 vertices / 300 bones, then 100 000 / 50 100 / 1500.
        for (nx, na, n_bones) in [(200, 50, 300), (500, 100, 1500)] {
        let mesh = tube(nx, na, 20.0);
        let joints = [4.0, 8.0, 12.0, 16.0];
        let mut next = rng(9);
        let examples: Vec<Vec<Vec3>> = (0..10)
            .map(|_| {
                let mut v = mesh.vertices().to_vec();
                for &j in &joints {
                    let m = mesh.with_vertices(v).unwrap();
                    v = bend(&m, j, next(), &RigidTransform::identity());
                }
                v
            })
            .collect();
        let t0 = Instant::now();
        let bones = abstract_bones(&mesh, &examples, &BoneOptions { n_bones: Some(n_bones), ..Default::default() }).unwrap();
        let t1 = Instant::now();
        let w = skinning_weights(&mesh, &examples, &bones, &SkinningOptions::default()).unwrap();
        let t2 = Instant::now();
        let e = lbs_errors(&mesh, &w, &bones.transforms, &examples).unwrap();
        let t3 = Instant::now();
        eprintln!(
            "#T {} #V {} #F {} #B {}: bones {:.2?}, weights {:.2?}, lbs×10 + errors {:.2?}; worst error {:.2e}",
            mesh.n_faces(),
            mesh.n_vertices(),
            examples.len(),
            bones.n_bones,
            t1 - t0,
            t2 - t1,
            t3 - t2,
            e.iter().cloned().fold(0.0, f64::max)
        );
        let t4 = Instant::now();
        let (mut bones, mut w) = (bones, w);
        let mut alt = Vec::new();
        for _ in 0..2 {
            refit_bone_transforms(&mesh, &examples, &w, &mut bones.transforms, 1).unwrap();
            let refit = lbs_errors(&mesh, &w, &bones.transforms, &examples).unwrap().iter().cloned().fold(0.0, f64::max);
            w = skinning_weights(&mesh, &examples, &bones, &SkinningOptions::default()).unwrap();
            let both = lbs_errors(&mesh, &w, &bones.transforms, &examples).unwrap().iter().cloned().fold(0.0, f64::max);
            alt.push(format!("({refit:.2e}, {both:.2e})"));
        }
        eprintln!("  alternations (worst error after transforms, after weights): {alt:?} in {:.2?}", t4.elapsed());
        }
    }
}
