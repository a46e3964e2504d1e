//! The detailed mesh as an engine rig: the Loop-subdivided rest mesh, skinning weights
//! carried through the subdivision operator and cut back to an influence limit, and one
//! blend-shape target per training example (the detail layer's basis, along the rest
//! normals), applied *before* skinning as engines (glTF morph targets, `UsdSkel`
//! blend shapes, Blender shape keys) do.
//!
//! This approximates the synthesis (Eq. 4), which displaces along the normals of the
//! subdivided *posed* base, in two ways: the displacement direction is the rest normal
//! carried by the skinning, and LBS of the subdivided rest with subdivided weights is not
//! the subdivision of LBS (weights and positions are both averaged). The cut to the
//! influence limit adds a third, measured by [`BlendShapeRig::max_cut_weight`].

use crate::detail_layer::{DetailLayer, DetailMode};
use crate::loop_subdivision::LoopSubdivision;
use crate::rig_frame::RigFrame;
use crate::skinning_weights::{lbs, SkinningWeights, MIN_WEIGHT};
use crate::{Error, Result, Vec3};
use rayon::prelude::*;

/// The detailed rig of one detail mode.
#[derive(Debug, Clone)]
pub struct BlendShapeRig {
    /// The detail mode whose basis the targets are.
    pub mode: DetailMode,
    /// The rest detailed mesh, #V_fine: the subdivided rest displaced by the mean detail
    /// along `normals` (every weight 0 gives the mean detail).
    pub rest: Vec<Vec3>,
    /// Area-weighted vertex normals of the subdivided rest (undisplaced), #V_fine.
    pub normals: Vec<Vec3>,
    /// The detailed triangles, 4^levels × #T.
    pub faces: Vec<[usize; 3]>,
    /// Skinning weights of the detailed vertices: `fine_from_coarse · W`, each row cut to
    /// its `max_influences` largest and renormalised.
    pub weights: SkinningWeights,
    /// The largest weight mass one vertex lost in the cut (before renormalising), 0..1.
    pub max_cut_weight: f64,
    /// Blend-shape offsets, #F × #V_fine: `target_f,i · normal_i`
    /// ([`DetailLayer::blend_shape_basis`]).
    pub targets: Vec<Vec<Vec3>>,
}

impl BlendShapeRig {
    /// Builds the rig of `layer` in `mode` for the base rest pose `rest` (#V) skinned by
    /// `weights`, cut to `max_influences` (≥ 1; engines take 4 or 8) per detailed vertex.
    pub fn new(rest: &[Vec3], weights: &SkinningWeights, layer: &DetailLayer, mode: DetailMode, max_influences: usize) -> Result<Self> {
        let sub = layer.subdivision();
        if rest.len() != sub.n_coarse() || weights.influences.len() != sub.n_coarse() {
            return Err(Error::ShapeMismatch { what: "rest vertices and weights of the detail layer's base", expected: sub.n_coarse(), got: rest.len().min(weights.influences.len()) });
        }
        // Above the model's limit of 8 too: measuring what the cut costs needs the uncut rig.
        if max_influences == 0 {
            return Err(Error::InvalidInput("max_influences must be at least 1".into()));
        }
        let fine = sub.apply(rest);
        let normals = layer.detailed_normals(&fine);
        let (mean, basis) = layer.blend_shape_basis(mode);
        let nf = fine.len();
        let rest_detailed = fine.iter().zip(&normals).zip(&mean).map(|((p, n), &h)| [p[0] + h * n[0], p[1] + h * n[1], p[2] + h * n[2]]).collect();
        let targets = basis.chunks(nf).map(|row| row.iter().zip(&normals).map(|(&h, n)| [h * n[0], h * n[1], h * n[2]]).collect()).collect();
        let (weights, max_cut_weight) = subdivided_weights(sub, weights, max_influences);
        Ok(Self { mode, rest: rest_detailed, normals, faces: layer.faces().to_vec(), weights, max_cut_weight, targets })
    }

    /// What an engine draws for `frame` (#V_fine): the rest plus the weighted targets, then
    /// linear blend skinning. `frame` must carry this rig's mode's weights (or none, for
    /// [`DetailMode::None`]).
    pub fn pose(&self, frame: &RigFrame) -> Result<Vec<Vec3>> {
        if frame.pose_from_rest.len() != self.weights.n_bones {
            return Err(Error::ShapeMismatch { what: "rig frame bone count", expected: self.weights.n_bones, got: frame.pose_from_rest.len() });
        }
        let mut shaped = self.rest.clone();
        match &frame.detail {
            Some(d) => {
                if d.mode != self.mode {
                    return Err(Error::InvalidInput(format!("the rig frame has {} detail weights, the rig is {}", d.mode.name(), self.mode.name())));
                }
                if d.weights.len() != self.targets.len() {
                    return Err(Error::ShapeMismatch { what: "blend-shape weights", expected: self.targets.len(), got: d.weights.len() });
                }
                shaped.par_iter_mut().enumerate().with_min_len(4096).for_each(|(i, p)| {
                    for (w, t) in d.weights.iter().zip(&self.targets) {
                        for k in 0..3 {
                            p[k] += w * t[i][k];
                        }
                    }
                });
            }
            None if self.mode != DetailMode::None => {
                return Err(Error::InvalidInput(format!("the rig frame has no detail weights, the rig is {}", self.mode.name())));
            }
            None => {}
        }
        Ok(lbs(&shaped, &self.weights, &frame.pose_from_rest))
    }
}

/// Skinning weights of the subdivided mesh: row `i` of `fine_from_coarse · W` (Loop
/// stencils are non-negative and sum to 1, so rows stay convex), cut to its
/// `max_influences` largest (ties by bone) and renormalised. Also the largest weight mass
/// the cut removed from one vertex.
pub fn subdivided_weights(sub: &LoopSubdivision, weights: &SkinningWeights, max_influences: usize) -> (SkinningWeights, f64) {
    let rows: Vec<(Vec<(usize, f64)>, f64)> = (0..sub.n_fine())
        .into_par_iter()
        .with_min_len(1024)
        .map(|i| {
            let mut acc: Vec<(usize, f64)> = sub.stencil(i).flat_map(|(c, a)| weights.influences[c].iter().map(move |&(b, w)| (b, a * w))).collect();
            acc.sort_unstable_by_key(|e| e.0);
            let mut merged: Vec<(usize, f64)> = Vec::with_capacity(acc.len());
            for (b, w) in acc {
                match merged.last_mut() {
                    Some(last) if last.0 == b => last.1 += w,
                    _ => merged.push((b, w)),
                }
            }
            merged.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
            let total: f64 = merged.iter().map(|e| e.1).sum();
            merged.truncate(max_influences);
            merged.retain(|e| e.1 > MIN_WEIGHT);
            let kept: f64 = merged.iter().map(|e| e.1).sum();
            merged.iter_mut().for_each(|e| e.1 /= kept);
            (merged, ((total - kept) / total).max(0.0))
        })
        .collect();
    let cut = rows.iter().map(|r| r.1).fold(0.0, f64::max);
    (SkinningWeights { influences: rows.into_iter().map(|r| r.0).collect(), n_bones: weights.n_bones }, cut)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::loop_subdivision::LoopSubdivision;

    /// Two triangles sharing an edge, each vertex on its own bone.
    fn quad() -> (Vec<[usize; 3]>, SkinningWeights) {
        let faces = vec![[0, 1, 2], [0, 2, 3]];
        let influences = (0..4).map(|b| vec![(b, 1.0)]).collect();
        (faces, SkinningWeights { influences, n_bones: 4 })
    }

    #[test]
    fn subdivided_weights_are_convex_and_cut_to_the_limit() {
        let (faces, w) = quad();
        let sub = LoopSubdivision::new(&faces, 4, 1).unwrap();
        let (full, cut_full) = subdivided_weights(&sub, &w, 8);
        assert_eq!(cut_full, 0.0);
        for (i, row) in full.influences.iter().enumerate() {
            let s: f64 = row.iter().map(|e| e.1).sum();
            assert!((s - 1.0).abs() < 1e-12, "row {i} sums to {s}");
            // Uncut, the fine weights are exactly the stencil (each coarse vertex its own bone).
            let mut stencil: Vec<(usize, f64)> = sub.stencil(i).filter(|e| e.1 > MIN_WEIGHT).collect();
            stencil.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
            assert_eq!(row.len(), stencil.len());
            for (a, b) in row.iter().zip(&stencil) {
                assert_eq!(a.0, b.0);
                assert!((a.1 - b.1).abs() < 1e-12);
            }
        }
        let (one, cut) = subdivided_weights(&sub, &w, 1);
        assert!(one.influences.iter().all(|r| r.len() == 1 && r[0].1 == 1.0));
        // An edge midpoint of the shared (interior) edge takes 3/8 + 3/8 + 1/8 + 1/8: cutting
        // to one influence removes 5/8 of its weight.
        assert!((cut - 5.0 / 8.0).abs() < 1e-12, "cut {cut}");
    }
}
