//! Loop subdivision (Loop 1987) as a precomputed linear operator.
//!
//! The fine-scale layer (§6.2) puts its displacements on the subdivided base mesh, and the
//! subdivision must be identical at extraction and at synthesis. It depends only on the
//! topology, so it is built once as a sparse matrix `fine_from_coarse` (#V_fine × #V) and a
//! frame costs one sparse product.

use crate::mesh::{sorted_edge, validate_faces};
use crate::{BufferFrame, Position, Result, Vec3};
use rayon::prelude::*;

/// `levels` rounds of Loop subdivision of a fixed topology.
///
/// Fine vertex numbering, per level: the coarse vertices keep their indices, then one new
/// vertex per edge in the order of [`crate::mesh::edges`] (sorted `(a, b)`, `a < b`).
/// Boundary edges (and non-manifold edges, which have more than two faces) are creases:
/// their new vertices are midpoints, and a vertex on exactly two crease edges follows the
/// boundary rule `3/4 v + 1/8 (a + b)`; a vertex on any other number of them stays put.
#[derive(Debug, Clone)]
pub struct LoopSubdivision {
    n_coarse: usize,
    levels: usize,
    /// CSR rows of `fine_from_coarse`: row `i` is `weights[offsets[i]..offsets[i+1]]`
    /// (32-bit indices: a frame reads the operator once, so its size is the stage's cost).
    offsets: Vec<u32>,
    columns: Vec<u32>,
    weights: Vec<f64>,
    fine_faces: Vec<[usize; 3]>,
    /// The weights as a frame reads them, where they repeat (see [`Patterns`]).
    patterns: Option<Patterns>,
}

/// Each row's weights as an index into a few distinct weight sequences: one level of Loop
/// has one per valence and position of the vertex itself among its sorted columns (and
/// the edge rule's few orders), so a frame reads 2 bytes a row, not 8 an entry (the
/// weights were 60% of the operator's bytes), with the same weights in the same order.
#[derive(Debug, Clone)]
struct Patterns {
    /// Row `i`'s weights are `weights[offsets[p]..offsets[p + 1]]`, `p = row[i]`.
    row: Vec<u16>,
    offsets: Vec<u32>,
    weights: Vec<f64>,
}

impl Patterns {
    /// `None` where the rows' weights repeat too little to pay (more than 2¹⁶ sequences,
    /// or more than an eighth of the entries: deeper levels compose many stencils).
    fn new(offsets: &[u32], weights: &[f64]) -> Option<Self> {
        let mut index: std::collections::HashMap<Vec<u64>, u16> = std::collections::HashMap::new();
        let mut p = Patterns { row: Vec::with_capacity(offsets.len().saturating_sub(1)), offsets: vec![0], weights: Vec::new() };
        for r in offsets.windows(2) {
            let w = &weights[r[0] as usize..r[1] as usize];
            let key: Vec<u64> = w.iter().map(|x| x.to_bits()).collect();
            // Below 2¹⁶: the loop returns as soon as there are more sequences.
            let next = index.len() as u16;
            let id = *index.entry(key).or_insert_with(|| {
                p.weights.extend_from_slice(w);
                p.offsets.push(p.weights.len() as u32);
                next
            });
            if index.len() > u16::MAX as usize || 8 * p.weights.len() > weights.len() {
                return None;
            }
            p.row.push(id);
        }
        Some(p)
    }
}

impl LoopSubdivision {
    /// Builds the operator for `faces` (#T over `n_vertices` vertices); `levels` may be 0.
    pub fn new(faces: &[[usize; 3]], n_vertices: usize, levels: usize) -> Result<Self> {
        validate_faces(faces, n_vertices)?;
        let mut rows: Vec<Vec<(usize, f64)>> = (0..n_vertices).map(|i| vec![(i, 1.0)]).collect();
        let mut current_faces = faces.to_vec();
        let mut n = n_vertices;
        for _ in 0..levels {
            let (level_rows, next_faces) = one_level(&current_faces, n);
            // Compose: row of the new level in terms of the original coarse vertices.
            rows = level_rows
                .par_iter()
                .map(|stencil| {
                    let mut acc: Vec<(usize, f64)> =
                        stencil.iter().flat_map(|&(j, w)| rows[j].iter().map(move |&(c, v)| (c, w * v))).collect();
                    acc.sort_unstable_by_key(|e| e.0);
                    let mut merged: Vec<(usize, f64)> = Vec::with_capacity(acc.len());
                    for (c, w) in acc {
                        match merged.last_mut() {
                            Some(last) if last.0 == c => last.1 += w,
                            _ => merged.push((c, w)),
                        }
                    }
                    merged
                })
                .collect();
            n = rows.len();
            current_faces = next_faces;
        }
        let entries: usize = rows.iter().map(|r| r.len()).sum();
        if entries >= u32::MAX as usize || n_vertices >= u32::MAX as usize {
            return Err(crate::Error::InvalidInput(format!(
                "Loop subdivision of {n_vertices} vertices to {levels} levels has {entries} stencil entries, more than 2³² − 1"
            )));
        }
        let mut offsets = Vec::with_capacity(rows.len() + 1);
        offsets.push(0);
        let (mut columns, mut weights) = (Vec::with_capacity(entries), Vec::with_capacity(entries));
        for row in rows {
            for (c, w) in row {
                columns.push(c as u32);
                weights.push(w);
            }
            offsets.push(columns.len() as u32);
        }
        let patterns = Patterns::new(&offsets, &weights);
        Ok(Self { n_coarse: n_vertices, levels, offsets, columns, weights, fine_faces: current_faces, patterns })
    }

    pub fn levels(&self) -> usize {
        self.levels
    }

    /// #V of the coarse mesh.
    pub fn n_coarse(&self) -> usize {
        self.n_coarse
    }

    /// #V of the fine mesh.
    pub fn n_fine(&self) -> usize {
        self.offsets.len() - 1
    }

    /// The fine triangles (4^levels × #T), orientation kept.
    pub fn fine_faces(&self) -> &[[usize; 3]] {
        &self.fine_faces
    }

    /// Row `i` of `fine_from_coarse`: `(coarse vertex, weight)` pairs summing to 1.
    pub fn stencil(&self, i: usize) -> impl Iterator<Item = (usize, f64)> + '_ {
        let r = self.offsets[i] as usize..self.offsets[i + 1] as usize;
        self.columns[r.clone()].iter().map(|&c| c as usize).zip(self.weights[r].iter().copied())
    }

    /// `fine_from_coarse` as CSR rows, for clients that subdivide elsewhere (the viewer's
    /// GPU path): fine vertex `i` is `Σ weights[k] · coarse[columns[k]]` over
    /// `k ∈ offsets[i]..offsets[i + 1]` (#V_fine + 1 offsets; columns below #V_coarse).
    pub fn csr(&self) -> (&[u32], &[u32], &[f64]) {
        (&self.offsets, &self.columns, &self.weights)
    }

    /// Bytes of the operator's data (rows, columns, weights, and their per-frame patterns).
    pub fn bytes(&self) -> usize {
        let patterns = self.patterns.as_ref().map_or(0, |p| 2 * p.row.len() + 4 * p.offsets.len() + 8 * p.weights.len());
        4 * (self.offsets.len() + self.columns.len()) + 8 * self.weights.len() + patterns
    }

    /// Bytes of the operator that one frame reads (on x86-64 with AVX2 and FMA, the
    /// patterns' rows in place of the offsets and weights where the weights repeat).
    pub fn frame_bytes(&self) -> usize {
        match &self.patterns {
            Some(p) => 2 * p.row.len() + 4 * p.offsets.len() + 8 * p.weights.len() + 4 * self.columns.len(),
            None => 4 * (self.offsets.len() + self.columns.len()) + 8 * self.weights.len(),
        }
    }

    /// Subdivides one set of coarse positions (#V, unchecked beyond the count): #V_fine.
    #[track_caller]
    pub fn apply(&self, coarse: &[Vec3]) -> Vec<Vec3> {
        let mut out = vec![[0.0; 3]; self.n_fine()];
        self.apply_into(coarse, BufferFrame::IDENTITY, &mut out);
        out
    }

    /// [`Self::apply`] into `out` (#V_fine), e.g. a buffer kept between frames, in `frame`
    /// (each row's `f64` sum minus `frame.origin`, over `frame.scale`, exact for a power of
    /// two; [`BufferFrame::IDENTITY`] gives the bits of [`Self::apply`]). `out` may be
    /// [`crate::Point4f`]: the same values rounded to `f32`.
    #[track_caller]
    pub fn apply_into<P: Position>(&self, coarse: &[Vec3], frame: BufferFrame, out: &mut [P]) {
        assert_eq!(coarse.len(), self.n_coarse, "coarse vertex count");
        assert_eq!(out.len(), self.n_fine(), "fine vertex count");
        out.par_chunks_mut(4096).enumerate().for_each(|(chunk, out)| {
            #[cfg(target_arch = "x86_64")]
            if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                // SAFETY: the running CPU supports AVX2 and FMA, checked just above.
                return unsafe { self.rows_into_avx2(chunk * 4096, coarse, frame, out) };
            }
            self.rows_into(chunk * 4096, coarse, frame, out)
        });
    }

    /// # Safety
    /// The running CPU must support AVX2.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn rows_into_avx2<P: Position>(&self, first: usize, coarse: &[Vec3], frame: BufferFrame, out: &mut [P]) {
        use std::arch::x86_64::*;
        // Each point's xyz in one register (`load_xyz0`), the weighted sum in fused
        // multiply-adds (a rounding difference from `rows_into`).
        let base = coarse.as_ptr() as *const f64;
        assert_eq!(coarse.len(), self.n_coarse, "coarse vertex count");
        assert!(first + out.len() < self.offsets.len(), "fine rows out of range");
        let o_ptr = out.as_mut_ptr() as *mut f64;
        let o32 = out.as_mut_ptr() as *mut f32;
        let orig = _mm256_setr_pd(frame.origin[0], frame.origin[1], frame.origin[2], 0.0);
        let inv_scale = _mm256_set1_pd(1.0 / frame.scale);
        // Row `first + i`'s weights, and where its columns start.
        let row = |i: usize, start: usize| -> (&[f64], usize) {
            match &self.patterns {
                // SAFETY: every pattern index and its offsets are in range, by construction
                // in `Patterns::new`, and a row's pattern is as long as the row.
                Some(p) => unsafe {
                    let k = *p.row.get_unchecked(first + i) as usize;
                    (p.weights.get_unchecked(*p.offsets.get_unchecked(k) as usize..*p.offsets.get_unchecked(k + 1) as usize), start)
                },
                // SAFETY: row `first + i` exists (asserted), its entries are within `weights`.
                None => unsafe {
                    let r = *self.offsets.get_unchecked(first + i) as usize..*self.offsets.get_unchecked(first + i + 1) as usize;
                    (self.weights.get_unchecked(r.clone()), r.start)
                },
            }
        };
        let mut start = self.offsets[first] as usize;
        for i in 0..out.len() {
            let (ws, at) = row(i, start);
            start = at + ws.len();
            // SAFETY: the row's entries are within `columns` (its weights are as many), and
            // every column is a coarse vertex, by construction in `new`.
            unsafe {
                let cols = self.columns.get_unchecked(at..start);
                let mut s = _mm256_setzero_pd();
                for (&c, &w) in cols.iter().zip(ws) {
                    s = _mm256_fmadd_pd(_mm256_set1_pd(w), crate::load_xyz0(base.add(3 * c as usize)), s);
                }
                let s = _mm256_mul_pd(_mm256_sub_pd(s, orig), inv_scale);
                if P::PADDED {
                    // The fourth lane: weights times the masked-out zero, 0. SAFETY: a
                    // `Point4f` is four f32, 16-byte aligned.
                    _mm_store_ps(o32.add(4 * i), _mm256_cvtpd_ps(s));
                } else {
                    _mm_storeu_pd(o_ptr.add(3 * i), _mm256_castpd256_pd128(s));
                    _mm_store_sd(o_ptr.add(3 * i + 2), _mm256_extractf128_pd::<1>(s));
                }
            }
        }
    }

    /// Rows `first..first + out.len()` of the product.
    fn rows_into<P: Position>(&self, first: usize, coarse: &[Vec3], frame: BufferFrame, out: &mut [P]) {
        let (o, inv) = (frame.origin, 1.0 / frame.scale);
        for (i, q) in out.iter_mut().enumerate() {
            let r = self.offsets[first + i] as usize..self.offsets[first + i + 1] as usize;
            let mut s = [0.0; 3];
            for (&c, &w) in self.columns[r.clone()].iter().zip(&self.weights[r]) {
                let p = &coarse[c as usize];
                s[0] += w * p[0];
                s[1] += w * p[1];
                s[2] += w * p[2];
            }
            *q = P::from_xyz([(s[0] - o[0]) * inv, (s[1] - o[1]) * inv, (s[2] - o[2]) * inv]);
        }
    }
}

/// Each new vertex as weights of the current ones.
type Stencils = Vec<Vec<(usize, f64)>>;

/// One round: the stencil of each new vertex in terms of the current ones, and new faces.
fn one_level(faces: &[[usize; 3]], n: usize) -> (Stencils, Vec<[usize; 3]>) {
    // (edge, opposite vertex) for every face corner, grouped by edge.
    let mut corners: Vec<([usize; 2], usize)> = Vec::with_capacity(3 * faces.len());
    for t in faces {
        for k in 0..3 {
            corners.push((sorted_edge(t[k], t[(k + 1) % 3]), t[(k + 2) % 3]));
        }
    }
    corners.sort_unstable();
    let mut edges: Vec<[usize; 2]> = Vec::new();
    let mut opposite: Vec<Vec<usize>> = Vec::new();
    for group in corners.chunk_by(|a, b| a.0 == b.0) {
        edges.push(group[0].0);
        opposite.push(group.iter().map(|g| g.1).collect());
    }
    let is_crease = |e: usize| opposite[e].len() != 2;

    let mut neighbours = vec![Vec::new(); n];
    let mut crease_neighbours = vec![Vec::new(); n];
    for (e, &[a, b]) in edges.iter().enumerate() {
        neighbours[a].push(b);
        neighbours[b].push(a);
        if is_crease(e) {
            crease_neighbours[a].push(b);
            crease_neighbours[b].push(a);
        }
    }

    let mut rows: Vec<Vec<(usize, f64)>> = Vec::with_capacity(n + edges.len());
    for v in 0..n {
        let nb = &neighbours[v];
        let cn = &crease_neighbours[v];
        rows.push(if nb.is_empty() || (!cn.is_empty() && cn.len() != 2) {
            vec![(v, 1.0)]
        } else if cn.len() == 2 {
            vec![(v, 0.75), (cn[0], 0.125), (cn[1], 0.125)]
        } else {
            let k = nb.len() as f64;
            let c = 0.375 + 0.25 * (2.0 * std::f64::consts::PI / k).cos();
            let beta = (0.625 - c * c) / k;
            let mut row = vec![(v, 1.0 - k * beta)];
            row.extend(nb.iter().map(|&u| (u, beta)));
            row
        });
    }
    for (e, &[a, b]) in edges.iter().enumerate() {
        rows.push(if is_crease(e) {
            vec![(a, 0.5), (b, 0.5)]
        } else {
            let o = &opposite[e];
            vec![(a, 0.375), (b, 0.375), (o[0], 0.125), (o[1], 0.125)]
        });
    }

    let edge_vertex = |a: usize, b: usize| {
        n + edges.binary_search(&sorted_edge(a, b)).expect("every face edge is in the edge list")
    };
    let mut fine = Vec::with_capacity(4 * faces.len());
    for &[a, b, c] in faces {
        let (ab, bc, ca) = (edge_vertex(a, b), edge_vertex(b, c), edge_vertex(c, a));
        fine.extend_from_slice(&[[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]);
    }
    (rows, fine)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::tests::octahedron;
    use crate::mesh::edges;

    #[test]
    fn the_vector_rows_match_the_plain_rows() {
        // Two levels of an octahedron moved far from the origin, the last vertex included:
        // the fused multiply-adds round differently, within a few units in the last place.
        let m = octahedron();
        let sub = LoopSubdivision::new(m.faces(), m.vertices().len(), 2).unwrap();
        let coarse: Vec<Vec3> = m.vertices().iter().enumerate().map(|(i, q)| [q[0] * 3.0 + 1e4, q[1] - 2e3 + i as f64 * 0.1, q[2] * 0.7 + 5e2]).collect();
        let got = sub.apply(&coarse);
        let mut plain = vec![[0.0; 3]; sub.n_fine()];
        sub.rows_into(0, &coarse, BufferFrame::IDENTITY, &mut plain);
        for (a, b) in got.iter().zip(&plain) {
            for k in 0..3 {
                assert!((a[k] - b[k]).abs() <= 4.0 * f64::EPSILON * b[k].abs(), "{a:?} vs {b:?}");
            }
        }
    }

    #[test]
    fn weight_patterns_give_the_same_bits_and_fewer_bytes() {
        // A twice-subdivided octahedron (valences 4 and 6) subdivided once more: its rows'
        // weights repeat, so a frame reads patterns; they must give the very same bits.
        let m = octahedron();
        let fine = LoopSubdivision::new(m.faces(), 6, 2).unwrap();
        let v: Vec<Vec3> = fine.apply(m.vertices()).iter().enumerate().map(|(i, q)| [q[0] + 1e3, q[1] * 2.0 + (i % 7) as f64 * 1e-3, q[2] - 40.0]).collect();
        let sub = LoopSubdivision::new(fine.fine_faces(), v.len(), 1).unwrap();
        let p = sub.patterns.as_ref().expect("one level of Loop repeats its weights");
        assert!(p.offsets.len() - 1 <= 40, "{} patterns", p.offsets.len() - 1);
        assert!(sub.frame_bytes() < sub.bytes() / 2);
        for i in 0..sub.n_fine() {
            let k = p.row[i] as usize;
            let want: Vec<f64> = sub.stencil(i).map(|e| e.1).collect();
            assert_eq!(&p.weights[p.offsets[k] as usize..p.offsets[k + 1] as usize], &want[..]);
        }
        let mut plain = sub.clone();
        plain.patterns = None;
        let (a, b) = (sub.apply(&v), plain.apply(&v));
        assert_eq!(a.iter().flatten().map(|x| x.to_bits()).collect::<Vec<_>>(), b.iter().flatten().map(|x| x.to_bits()).collect::<Vec<_>>());
        // Padded output in a frame near the mesh: the same sums minus the origin, over the
        // scale, rounded to f32 (to the bit), a zero fourth coordinate.
        let frame = BufferFrame { origin: [1e3 + 0.25, 0.5, -40.0], scale: 0.25 };
        let mut padded = vec![crate::Point4f([f32::NAN; 4]); sub.n_fine()];
        sub.apply_into(&v, frame, &mut padded);
        assert!(padded.iter().zip(&a).all(|(p, q)| (0..3).all(|k| p.0[k].to_bits() == (((q[k] - frame.origin[k]) * 4.0) as f32).to_bits()) && p.0[3] == 0.0));
    }

    #[test]
    fn counts_follow_euler() {
        let m = octahedron();
        for levels in 0..3 {
            let s = LoopSubdivision::new(m.faces(), m.n_vertices(), levels).unwrap();
            // Closed genus-0 mesh: V' = V + E, T' = 4T, E' = 2E + 3T per level.
            let (mut v, mut e, mut t) = (6usize, 12usize, 8usize);
            for _ in 0..levels {
                (v, e, t) = (v + e, 2 * e + 3 * t, 4 * t);
            }
            assert_eq!((s.n_fine(), s.fine_faces().len(), edges(s.fine_faces()).len()), (v, t, e));
            for i in 0..s.n_fine() {
                let sum: f64 = s.stencil(i).map(|(_, w)| w).sum();
                assert!((sum - 1.0).abs() < 1e-12, "row {i} sums to {sum}");
            }
        }
    }

    #[test]
    fn stencil_reference_values() {
        // Octahedron, valence 4: β = (5/8 − (3/8 + 1/4·cos(π/2))²)/4 = (5/8 − 9/64)/4 = 31/256.
        let m = octahedron();
        let s = LoopSubdivision::new(m.faces(), m.n_vertices(), 1).unwrap();
        let row0: Vec<(usize, f64)> = s.stencil(0).collect();
        assert_eq!(row0.len(), 5);
        let beta = 31.0 / 256.0;
        for (c, w) in row0 {
            let want = if c == 0 { 1.0 - 4.0 * beta } else { beta };
            assert!((w - want).abs() < 1e-15, "vertex {c}: {w} vs {want}");
        }
        // Subdividing a sphere-like mesh shrinks it a little, never past the origin.
        let fine = s.apply(m.vertices());
        assert!((fine[0][0] - (1.0 - 4.0 * beta)).abs() < 1e-15);
        assert!(fine.iter().all(|q| q.iter().map(|x| x * x).sum::<f64>() < 1.0 + 1e-12));
    }

    #[test]
    fn affine_functions_are_reproduced_on_a_flat_grid() {
        // A planar strip with a boundary: Loop subdivision reproduces planes, and boundary
        // vertices follow the boundary curve rule.
        let v: Vec<Vec3> = (0..8).map(|i| [(i / 2) as f64, (i % 2) as f64, 0.0]).collect();
        let f: Vec<[usize; 3]> = (0..3).flat_map(|c| {
            let (a, b, cc, d) = (2 * c, 2 * c + 1, 2 * c + 2, 2 * c + 3);
            [[a, cc, b], [b, cc, d]]
        }).collect();
        let s = LoopSubdivision::new(&f, 8, 2).unwrap();
        let lift = |q: &Vec3| 2.0 * q[0] - 3.0 * q[1] + 0.5;
        let coarse: Vec<Vec3> = v.iter().map(|q| [q[0], q[1], lift(q)]).collect();
        for q in s.apply(&coarse) {
            assert!((q[2] - lift(&q)).abs() < 1e-12);
        }
    }
}
