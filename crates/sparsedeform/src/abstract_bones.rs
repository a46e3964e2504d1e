//! Abstract bones: triangles clustered by their rotation sequences over all examples (§6.1).
//!
//! Following James & Twigg 2005 ("Skinning mesh animations"), as the paper does, triangles
//! whose rotations agree over every example form one bone; each bone then gets one rigid
//! transform per example. The clustering here is k-means (Lloyd) on per-triangle features:
//! the 9 rotation-matrix entries per example (so distances measure rotation differences, with
//! no quaternion sign ambiguity) and the triangle centroid in the rest pose and each example,
//! scaled by `spatial_weight / largest side` (spatial coherence; it also splits parts that
//! rotate alike but translate differently). The seeds are farthest-point samples in feature
//! space (of features averaged over two rings of neighbours, so the sheared triangles at a
//! joint, whose rotations are outliers, are not picked first), after which each triangle only considers its own bone and its edge neighbours'
//! bones, so an iteration costs O(#T) rather than O(#T·#B). Finally every bone is made a
//! connected region of the mesh.

use crate::deformation_gradient::{polar_rotation, triangle_rotation_matrices};
use crate::rigid_alignment::{rigid_alignment, AlignOptions, RigidTransform};
use crate::{Error, Result, TriMesh, Vec3};
use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;

/// Options of [`abstract_bones`].
#[derive(Debug, Clone)]
pub struct BoneOptions {
    /// The number of bones asked for; `None` gives [`default_bone_count`]. The result can
    /// have fewer (empty clusters are removed) or, on a mesh of several connected pieces,
    /// a few more (a bone never spans two pieces).
    pub n_bones: Option<usize>,
    /// Weight of the centroid positions (in units of the rest mesh's largest side) against
    /// the rotation entries. Default 1.
    pub spatial_weight: f64,
    /// At most this many Lloyd iterations (default 30); they stop early once no triangle moves.
    pub max_iterations: usize,
    /// Picks the first seed triangle (default 0); everything else is deterministic.
    pub seed: u64,
}

impl Default for BoneOptions {
    fn default() -> Self {
        Self { n_bones: None, spatial_weight: 1.0, max_iterations: 30, seed: 0 }
    }
}

/// Bones and their motions.
#[derive(Debug, Clone, PartialEq)]
pub struct AbstractBones {
    /// The bone of every triangle, #T, values in `0..n_bones`; each bone's triangles form one
    /// edge-connected region and no bone is empty.
    pub face_bone: Vec<usize>,
    /// #B.
    pub n_bones: usize,
    /// `transforms[f][b]`: bone `b`'s `example_from_rest` rigid transform (scale 1) in
    /// example `f`, #F × #B; the least-squares fit over the bone's vertices, weighted by the
    /// areas of its triangles.
    pub transforms: Vec<Vec<RigidTransform>>,
}

impl AbstractBones {
    /// The bones sharing a mesh edge with each bone, #B sorted lists (not including itself).
    pub fn bone_neighbours(&self, mesh: &TriMesh) -> Vec<Vec<usize>> {
        bone_neighbours(&mesh.face_neighbours(), &self.face_bone, self.n_bones)
    }
}

/// The default bone count for `n_faces` triangles: `clamp(#T / 40, 50, 1500)`, at most #T.
/// (The paper used 250–1400 bones for meshes of 10K–50K vertices, i.e. 20K–100K triangles.)
pub fn default_bone_count(n_faces: usize) -> usize {
    (n_faces / 40).clamp(50, 1500).min(n_faces)
}

/// Clusters `reference`'s triangles into bones by their motion over `examples` (#F lists of
/// #V positions, the topology of `reference`, at least one) and fits each bone's rigid
/// transform per example.
pub fn abstract_bones(reference: &TriMesh, examples: &[Vec<Vec3>], options: &BoneOptions) -> Result<AbstractBones> {
    let nt = reference.n_faces();
    if examples.is_empty() {
        return Err(Error::InvalidInput("abstract bones need at least one example".into()));
    }
    let k = options.n_bones.unwrap_or_else(|| default_bone_count(nt));
    if k == 0 || k > nt {
        return Err(Error::InvalidInput(format!("cannot make {k} bones from {nt} triangles")));
    }
    if !(options.spatial_weight.is_finite() && options.spatial_weight >= 0.0) {
        return Err(Error::InvalidInput(format!("spatial_weight must be finite and non-negative, got {}", options.spatial_weight)));
    }
    let rotations = triangle_rotation_matrices(reference, examples)?;
    let features = Features::new(reference, examples, &rotations, options.spatial_weight);
    let adjacency = reference.face_neighbours();
    let areas = reference.face_areas();
    // Seeds from smoothed features: sheared triangles at joints have outlying rotations and
    // would otherwise be picked first by farthest-point sampling.
    let smooth = features.smoothed(&adjacency, 2);
    let mut label = farthest_point_seeds(&smooth, k, (options.seed % nt as u64) as usize);
    lloyd(&features, &adjacency, &areas, &mut label, k, options.max_iterations);
    let (face_bone, n_bones) = make_connected(&adjacency, label, k);
    let transforms = bone_transforms(reference, examples, &face_bone, n_bones)?;
    Ok(AbstractBones { face_bone, n_bones, transforms })
}

/// Each bone's `example_from_rest` rigid transform in every example, #F × #B: the
/// area-weighted least-squares fit (crate::rigid_alignment) over the vertices of the bone's
/// triangles, each vertex weighted by a third of its incident bone-triangle areas. A bone
/// whose vertices cannot fix a rotation (collinear) gets the polar factor of its
/// cross-covariance and the motion of its centroid.
pub fn bone_transforms(
    reference: &TriMesh,
    examples: &[Vec<Vec3>],
    face_bone: &[usize],
    n_bones: usize,
) -> Result<Vec<Vec<RigidTransform>>> {
    if face_bone.len() != reference.n_faces() {
        return Err(Error::ShapeMismatch { what: "face_bone length", expected: reference.n_faces(), got: face_bone.len() });
    }
    if let Some(index) = face_bone.iter().position(|&b| b >= n_bones) {
        return Err(Error::IndexOutOfRange { what: "bone of a face", index: face_bone[index], len: n_bones });
    }
    for ex in examples {
        crate::deformation_gradient::validate_example(reference, ex)?;
    }
    // (bone, vertex, weight) merged into per-bone vertex lists.
    let mut entries: Vec<(usize, usize, f64)> = Vec::with_capacity(3 * face_bone.len());
    for ((t, &b), a) in reference.faces().iter().zip(face_bone).zip(reference.face_areas()) {
        for &v in t {
            entries.push((b, v, a / 3.0));
        }
    }
    entries.sort_unstable_by_key(|x| (x.0, x.1));
    let mut members: Vec<(Vec<usize>, Vec<f64>)> = vec![(Vec::new(), Vec::new()); n_bones];
    for group in entries.chunk_by(|x, y| x.0 == y.0 && x.1 == y.1) {
        let (b, v) = (group[0].0, group[0].1);
        members[b].0.push(v);
        members[b].1.push(group.iter().map(|e| e.2).sum());
    }
    let rest = reference.vertices();
    Ok(examples
        .iter()
        .map(|ex| {
            members
                .par_iter()
                .map(|(verts, w)| {
                    if verts.is_empty() {
                        return RigidTransform::identity();
                    }
                    let src: Vec<Vec3> = verts.iter().map(|&v| rest[v]).collect();
                    let dst: Vec<Vec3> = verts.iter().map(|&v| ex[v]).collect();
                    let opts = AlignOptions { weights: Some(w), ..Default::default() };
                    rigid_alignment(&src, &dst, &opts).unwrap_or_else(|_| centroid_fallback(&src, &dst, w))
                })
                .collect()
        })
        .collect())
}

/// For points that do not fix a rotation: the polar factor of the weighted cross-covariance
/// (one of the rotations that fit) and the centroid motion.
fn centroid_fallback(src: &[Vec3], dst: &[Vec3], w: &[f64]) -> RigidTransform {
    let total: f64 = w.iter().sum::<f64>().max(f64::MIN_POSITIVE);
    let cs: Vector3<f64> = src.iter().zip(w).map(|(q, &a)| a * Vector3::from(*q)).sum::<Vector3<f64>>() / total;
    let ct: Vector3<f64> = dst.iter().zip(w).map(|(q, &a)| a * Vector3::from(*q)).sum::<Vector3<f64>>() / total;
    let mut h = Matrix3::zeros();
    for ((s, t), &a) in src.iter().zip(dst).zip(w) {
        h += a * (Vector3::from(*t) - ct) * (Vector3::from(*s) - cs).transpose();
    }
    let rotation = if h.norm() > 0.0 { polar_rotation(&h) } else { Matrix3::identity() };
    RigidTransform { rotation, translation: ct - rotation * cs, scale: 1.0 }
}

/// Per-triangle feature vectors, #T × D, row-major.
struct Features {
    dim: usize,
    data: Vec<f64>,
}

impl Features {
    fn new(reference: &TriMesh, examples: &[Vec<Vec3>], rotations: &[Vec<Matrix3<f64>>], spatial_weight: f64) -> Self {
        let nt = reference.n_faces();
        let nf = examples.len();
        let dim = 9 * nf + 3 * (nf + 1);
        let side = reference.largest_side();
        let scale = if side > 0.0 { spatial_weight / side } else { 0.0 };
        let faces = reference.faces();
        let mut data = vec![0.0; nt * dim];
        data.par_chunks_mut(dim).enumerate().for_each(|(t, row)| {
            let mut k = 0;
            for ex in rotations {
                row[k..k + 9].copy_from_slice(ex[t].as_slice());
                k += 9;
            }
            for pos in std::iter::once(reference.vertices()).chain(examples.iter().map(|e| e.as_slice())) {
                for c in 0..3 {
                    row[k + c] = scale * faces[t].iter().map(|&v| pos[v][c]).sum::<f64>() / 3.0;
                }
                k += 3;
            }
        });
        Self { dim, data }
    }

    /// Each row replaced by the mean over itself and its edge neighbours, `passes` times.
    fn smoothed(&self, adjacency: &[Vec<usize>], passes: usize) -> Self {
        let dim = self.dim;
        let mut cur = Self { dim, data: self.data.clone() };
        for _ in 0..passes {
            let mut next = vec![0.0; cur.data.len()];
            next.par_chunks_mut(dim).enumerate().for_each(|(t, row)| {
                row.copy_from_slice(cur.row(t));
                for &g in &adjacency[t] {
                    row.iter_mut().zip(cur.row(g)).for_each(|(a, b)| *a += b);
                }
                let n = (1 + adjacency[t].len()) as f64;
                row.iter_mut().for_each(|a| *a /= n);
            });
            cur.data = next;
        }
        cur
    }

    fn row(&self, t: usize) -> &[f64] {
        &self.data[t * self.dim..(t + 1) * self.dim]
    }
}

#[inline]
fn dist2(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
}

/// `k` farthest-point seeds in feature space starting from triangle `first`; returns each
/// triangle's nearest seed (the initial labels). A triangle is skipped when the triangle
/// inequality shows the new seed cannot be nearer than its current one
/// (`d(s, c) ≥ 2·d(t, c)`), so late seeds touch only their neighbourhood: far below the
/// O(#T·k·D) of the plain method.
fn farthest_point_seeds(features: &Features, k: usize, first: usize) -> Vec<usize> {
    let nt = features.data.len() / features.dim;
    let mut nearest = vec![(f64::INFINITY, 0usize); nt];
    let mut seeds: Vec<usize> = Vec::with_capacity(k);
    let mut seed = first;
    for c in 0..k {
        let s = features.row(seed);
        let to_seed: Vec<f64> = seeds.par_iter().map(|&o| dist2(s, features.row(o))).collect();
        seeds.push(seed);
        nearest.par_iter_mut().enumerate().for_each(|(t, n)| {
            if n.0.is_finite() && 4.0 * n.0 <= to_seed[n.1] {
                return;
            }
            let d = dist2(features.row(t), s);
            if d < n.0 {
                *n = (d, c);
            }
        });
        nearest[seed] = (0.0, c);
        // Ties go to the lowest index, for determinism.
        seed = (0..nt).fold(0, |best, t| if nearest[t].0 > nearest[best].0 { t } else { best });
    }
    nearest.into_iter().map(|n| n.1).collect()
}

/// Lloyd iterations with local candidates: a triangle may only move to a bone of one of its
/// edge neighbours, which keeps bones compact and each iteration O(#T·D).
fn lloyd(features: &Features, adjacency: &[Vec<usize>], areas: &[f64], label: &mut [usize], k: usize, max_iterations: usize) {
    let dim = features.dim;
    let nt = label.len();
    for _ in 0..max_iterations {
        // Area-weighted centres (tiny floor so zero-area triangles still count).
        let mut centre = vec![0.0; k * dim];
        let mut mass = vec![0.0; k];
        for t in 0..nt {
            let a = areas[t].max(1e-300);
            mass[label[t]] += a;
            for (c, x) in centre[label[t] * dim..(label[t] + 1) * dim].iter_mut().zip(features.row(t)) {
                *c += a * x;
            }
        }
        for b in 0..k {
            if mass[b] > 0.0 {
                centre[b * dim..(b + 1) * dim].iter_mut().for_each(|c| *c /= mass[b]);
            }
        }
        let old = label.to_vec();
        let moved: usize = label
            .par_iter_mut()
            .enumerate()
            .map(|(t, l)| {
                let row = features.row(t);
                let mut best = (dist2(row, &centre[old[t] * dim..(old[t] + 1) * dim]), old[t]);
                for &g in &adjacency[t] {
                    let b = old[g];
                    if b != best.1 && mass[b] > 0.0 {
                        let d = dist2(row, &centre[b * dim..(b + 1) * dim]);
                        if d < best.0 || (d == best.0 && b < best.1) {
                            best = (d, b);
                        }
                    }
                }
                *l = best.1;
                usize::from(best.1 != old[t])
            })
            .sum();
        if moved == 0 {
            break;
        }
    }
}

/// Makes every bone one edge-connected region: a bone keeps its largest component, and
/// every other component joins the neighbouring bone it shares most edges with (a
/// component with no neighbour — a whole piece of a disconnected mesh — becomes a new
/// bone). Then empty bones are removed and the rest renumbered in order. Returns
/// `(face_bone, n_bones)`.
fn make_connected(adjacency: &[Vec<usize>], mut label: Vec<usize>, mut k: usize) -> (Vec<usize>, usize) {
    let nt = label.len();
    loop {
        let (comp, n_comp) = components(adjacency, &label);
        let mut size = vec![0usize; n_comp];
        for &c in &comp {
            size[c] += 1;
        }
        // The kept component of each bone: the largest, ties to the lowest component id.
        let mut kept = vec![usize::MAX; k];
        let mut comp_bone = vec![0usize; n_comp];
        for t in 0..nt {
            comp_bone[comp[t]] = label[t];
        }
        for c in 0..n_comp {
            let b = comp_bone[c];
            if kept[b] == usize::MAX || size[c] > size[kept[b]] {
                kept[b] = c;
            }
        }
        let stray: Vec<usize> = (0..n_comp).filter(|&c| kept[comp_bone[c]] != c).collect();
        if stray.is_empty() {
            break;
        }
        // Edges shared with other bones' kept components, per stray component. Joining a
        // kept component keeps that bone connected and only grows it, so this terminates.
        let mut target: Vec<Vec<usize>> = vec![Vec::new(); n_comp];
        for t in 0..nt {
            if kept[label[t]] == comp[t] {
                continue;
            }
            for &g in &adjacency[t] {
                if label[g] != label[t] && kept[label[g]] == comp[g] {
                    target[comp[t]].push(label[g]);
                }
            }
        }
        let mut changed = false;
        let mut new_label = vec![usize::MAX; n_comp];
        for &c in &stray {
            target[c].sort_unstable();
            // The most shared edges; ties to the lowest bone.
            let mut best: Option<(usize, usize)> = None;
            for g in target[c].chunk_by(|a, b| a == b) {
                if best.is_none_or(|(n, _)| g.len() > n) {
                    best = Some((g.len(), g[0]));
                }
            }
            if let Some((_, b)) = best {
                new_label[c] = b;
                changed = true;
            }
        }
        if !changed {
            // No stray touches a kept region (a piece of a disconnected mesh): the first
            // becomes a bone of its own.
            new_label[stray[0]] = k;
            k += 1;
        }
        for t in 0..nt {
            if new_label[comp[t]] != usize::MAX {
                label[t] = new_label[comp[t]];
            }
        }
    }
    // Remove empty bones, keeping the order of the old ids.
    let mut used = vec![false; k];
    for &b in &label {
        used[b] = true;
    }
    let mut renumber = vec![usize::MAX; k];
    let mut n = 0;
    for b in 0..k {
        if used[b] {
            renumber[b] = n;
            n += 1;
        }
    }
    for b in &mut label {
        *b = renumber[*b];
    }
    (label, n)
}

/// Edge-connected components of same-label triangles: `(component of each triangle, count)`,
/// numbered in order of their lowest triangle.
fn components(adjacency: &[Vec<usize>], label: &[usize]) -> (Vec<usize>, usize) {
    let nt = label.len();
    let mut comp = vec![usize::MAX; nt];
    let mut n = 0;
    let mut stack = Vec::new();
    for s in 0..nt {
        if comp[s] != usize::MAX {
            continue;
        }
        comp[s] = n;
        stack.push(s);
        while let Some(t) = stack.pop() {
            for &g in &adjacency[t] {
                if comp[g] == usize::MAX && label[g] == label[s] {
                    comp[g] = n;
                    stack.push(g);
                }
            }
        }
        n += 1;
    }
    (comp, n)
}

/// The bones sharing a mesh edge with each bone, #B sorted lists.
pub(crate) fn bone_neighbours(adjacency: &[Vec<usize>], face_bone: &[usize], n_bones: usize) -> Vec<Vec<usize>> {
    let mut nb = vec![Vec::new(); n_bones];
    for (t, adj) in adjacency.iter().enumerate() {
        for &g in adj {
            if face_bone[g] != face_bone[t] {
                nb[face_bone[t]].push(face_bone[g]);
            }
        }
    }
    for n in &mut nb {
        n.sort_unstable();
        n.dedup();
    }
    nb
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use nalgebra::{Rotation3, Unit};

    /// An open tube along x from 0 to `length`, radius 0.5: `nx + 1` rings of `na` vertices.
    pub(crate) fn tube(nx: usize, na: usize, length: f64) -> TriMesh {
        let mut v = Vec::new();
        for i in 0..=nx {
            for j in 0..na {
                let a = std::f64::consts::TAU * j as f64 / na as f64;
                v.push([length * i as f64 / nx as f64, 0.5 * a.cos(), 0.5 * a.sin()]);
            }
        }
        let mut f = Vec::new();
        for i in 0..nx {
            for j in 0..na {
                let (a, b) = (i * na + j, i * na + (j + 1) % na);
                let (c, d) = (a + na, b + na);
                f.push([a, b, d]);
                f.push([a, d, c]);
            }
        }
        TriMesh::new(v, f).unwrap()
    }

    /// The tube bent at `x = joint` about the z axis by `angle`, then moved rigidly by `whole`.
    pub(crate) fn bend(mesh: &TriMesh, joint: f64, angle: f64, whole: &RigidTransform) -> Vec<Vec3> {
        let r = Rotation3::from_axis_angle(&Vector3::z_axis(), angle);
        let pivot = Vector3::new(joint, 0.0, 0.0);
        mesh.vertices()
            .iter()
            .map(|&q| {
                let q = Vector3::from(q);
                let bent = if q.x > joint + 1e-9 { r * (q - pivot) + pivot } else { q };
                whole.apply(bent.into())
            })
            .collect()
    }

    fn motion(k: usize) -> RigidTransform {
        let axis = Unit::new_normalize(Vector3::new(0.3, 1.0 - k as f64 * 0.2, 0.4));
        RigidTransform {
            rotation: *Rotation3::from_axis_angle(&axis, 0.4 * k as f64).matrix(),
            translation: Vector3::new(0.1 * k as f64, -0.2, 0.05 * k as f64),
            scale: 1.0,
        }
    }

    fn bent_examples(mesh: &TriMesh) -> Vec<Vec<Vec3>> {
        [0.6, -0.4, 1.0, 0.3].iter().enumerate().map(|(k, &a)| bend(mesh, 2.0, a, &motion(k))).collect()
    }

    fn assert_connected(mesh: &TriMesh, bones: &AbstractBones) {
        let (_, n) = components(&mesh.face_neighbours(), &bones.face_bone);
        assert_eq!(n, bones.n_bones, "one component per bone");
        let mut seen = vec![false; bones.n_bones];
        bones.face_bone.iter().for_each(|&b| seen[b] = true);
        assert!(seen.iter().all(|&s| s), "no empty bone");
    }

    #[test]
    fn two_bones_find_the_two_rigid_halves() {
        let mesh = tube(16, 12, 4.0);
        let examples = bent_examples(&mesh);
        let bones = abstract_bones(&mesh, &examples, &BoneOptions { n_bones: Some(2), ..Default::default() }).unwrap();
        assert_eq!(bones.n_bones, 2);
        assert_connected(&mesh, &bones);
        let x = |t: &[usize; 3]| t.map(|i| mesh.vertices()[i][0]);
        let (mut left, mut right) = (Vec::new(), Vec::new());
        for (t, &b) in mesh.faces().iter().zip(&bones.face_bone) {
            let xs = x(t);
            if xs.iter().all(|&q| q <= 2.0 + 1e-9) {
                left.push(b);
            } else if xs.iter().all(|&q| q > 2.0 + 1e-9) {
                right.push(b);
            }
        }
        assert!(left.iter().all(|&b| b == left[0]) && right.iter().all(|&b| b == right[0]));
        assert_ne!(left[0], right[0]);
        // The joint triangles join one of the halves; the other bone is exactly rigid and
        // its transform is that half's motion.
        let joint: Vec<usize> = (0..mesh.n_faces())
            .filter(|&t| { let xs = x(&mesh.faces()[t]); xs.iter().any(|&q| q <= 2.0 + 1e-9) && xs.iter().any(|&q| q > 2.0 + 1e-9) })
            .map(|t| bones.face_bone[t])
            .collect();
        assert!(joint.iter().all(|&b| b == joint[0]));
        let rigid = 1 - joint[0];
        for (k, ex) in examples.iter().enumerate() {
            for (t, &b) in mesh.faces().iter().zip(&bones.face_bone) {
                if b == rigid {
                    for &v in t {
                        let got = bones.transforms[k][b].apply(mesh.vertices()[v]);
                        assert!((Vector3::from(got) - Vector3::from(ex[v])).norm() < 1e-9);
                    }
                }
            }
        }
    }

    #[test]
    fn many_bones_are_connected_and_deterministic() {
        let mesh = tube(20, 10, 4.0);
        let examples = bent_examples(&mesh);
        let opts = BoneOptions { n_bones: Some(25), ..Default::default() };
        let a = abstract_bones(&mesh, &examples, &opts).unwrap();
        let b = abstract_bones(&mesh, &examples, &opts).unwrap();
        assert_eq!(a, b);
        assert!(a.n_bones <= 25 && a.n_bones >= 10, "{}", a.n_bones);
        assert_connected(&mesh, &a);
        assert_eq!(a.transforms.len(), examples.len());
        assert!(a.transforms.iter().all(|t| t.len() == a.n_bones));
        let nb = a.bone_neighbours(&mesh);
        assert!(nb.iter().enumerate().all(|(i, n)| !n.contains(&i) && !n.is_empty()));
    }

    #[test]
    fn connectivity_is_enforced() {
        // Labels alternating by ring: bone 0 has many components.
        let mesh = tube(6, 8, 3.0);
        let label: Vec<usize> = (0..mesh.n_faces()).map(|t| (t / 16) % 2).collect();
        let (fb, n) = make_connected(&mesh.face_neighbours(), label, 2);
        let (_, nc) = components(&mesh.face_neighbours(), &fb);
        assert_eq!(nc, n);
        // Two disjoint pieces under one label: the second becomes its own bone.
        let mut v = mesh.vertices().to_vec();
        let mut f = mesh.faces().to_vec();
        let nv = v.len();
        v.extend(mesh.vertices().iter().map(|q| [q[0] + 10.0, q[1], q[2]]));
        f.extend(mesh.faces().iter().map(|t| t.map(|i| i + nv)));
        let two = TriMesh::new(v, f).unwrap();
        let (fb, n) = make_connected(&two.face_neighbours(), vec![0; two.n_faces()], 1);
        assert_eq!(n, 2);
        assert_eq!(components(&two.face_neighbours(), &fb).1, 2);
    }

    #[test]
    fn rejects_bad_input() {
        let mesh = tube(4, 6, 2.0);
        let ex = vec![mesh.vertices().to_vec()];
        for n in [0, mesh.n_faces() + 1] {
            let e = abstract_bones(&mesh, &ex, &BoneOptions { n_bones: Some(n), ..Default::default() }).unwrap_err();
            assert!(e.to_string().contains("bones"), "{e}");
        }
        assert!(abstract_bones(&mesh, &[], &BoneOptions::default()).is_err());
        assert!(matches!(
            abstract_bones(&mesh, &[mesh.vertices()[1..].to_vec()], &BoneOptions::default()),
            Err(Error::ShapeMismatch { .. })
        ));
        let mut nan = ex[0].clone();
        nan[3][1] = f64::NAN;
        assert!(matches!(abstract_bones(&mesh, &[nan], &BoneOptions::default()), Err(Error::NonFinite { .. })));
        assert_eq!(default_bone_count(20_000), 500);
        assert_eq!(default_bone_count(30), 30);
    }
}
