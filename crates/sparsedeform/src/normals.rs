//! Vertex normals of a triangle mesh.

use crate::mesh::p;
use crate::{BufferFrame, Position, TriMesh, Vec3};
use nalgebra::Vector3;

/// How face normals are weighted when summed at a vertex.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum NormalWeighting {
    /// By the triangle's area (the plain sum of cross products).
    Area,
    /// By the triangle's angle at the vertex (Thürmer & Wüthrich 1998): independent of
    /// how a region is tessellated, the default.
    #[default]
    Angle,
}

/// Unit vertex normals, #V; a vertex whose faces cancel out gets a zero normal.
pub fn vertex_normals(mesh: &TriMesh, weighting: NormalWeighting) -> Vec<Vec3> {
    vertex_normals_of(mesh.vertices(), mesh.faces(), weighting)
}

/// [`vertex_normals`] on raw arrays that the caller has already validated: `vertices` #V,
/// `faces` #T indexing them. Per-frame synthesis calls this with new positions.
pub fn vertex_normals_of(vertices: &[Vec3], faces: &[[usize; 3]], weighting: NormalWeighting) -> Vec<Vec3> {
    let mut acc = vec![Vector3::<f64>::zeros(); vertices.len()];
    for t in faces {
        let q = [p(vertices, t[0]), p(vertices, t[1]), p(vertices, t[2])];
        let cross = (q[1] - q[0]).cross(&(q[2] - q[0]));
        match weighting {
            NormalWeighting::Area => {
                for &i in t {
                    acc[i] += cross;
                }
            }
            NormalWeighting::Angle => {
                let len = cross.norm();
                if len == 0.0 {
                    continue;
                }
                let n = cross / len;
                for k in 0..3 {
                    let e1 = q[(k + 1) % 3] - q[k];
                    let e2 = q[(k + 2) % 3] - q[k];
                    acc[t[k]] += n * e1.angle(&e2);
                }
            }
        }
    }
    acc.into_iter()
        .map(|n| {
            let len = n.norm();
            if len > 0.0 { (n / len).into() } else { [0.0; 3] }
        })
        .collect()
}

/// Area-weighted unit vertex normals of one fixed topology, for per-frame use (the
/// fine-scale layer, Eq. 4). Built once: every vertex's incident triangles as fans of its
/// neighbours (a closed fan `n_0, n_1, …, n_0` around an interior vertex, open fans at a
/// border, one fan per triangle where the neighbourhood is not a disc), so that a frame
/// computes each vertex's normal as a gather over its own fans,
/// `n_i ∝ Σ_t (p_{n_t} − p_i) × (p_{n_{t+1}} − p_i)`: the sum of its triangles' cross
/// products (each taken at corner `i`), with no per-face buffer written and read back and
/// nothing shared between vertices, so [`Self::normal_at`] can be fused into a caller's pass.
/// Extraction and synthesis of details use this same operator, so their normals agree exactly.
#[derive(Debug, Clone)]
pub struct VertexNormalsOperator {
    /// Vertex `i`'s fans are `fans[offsets[i]..offsets[i + 1]]`: neighbour indices, the
    /// first of each fan marked with [`FAN_START`].
    offsets: Vec<u32>,
    fans: Vec<u32>,
    /// The same fans regrouped for [`Self::displace_span`]'s four-vertex gather.
    groups: FanGroups,
}

/// Marks the first neighbour of a fan (no triangle closes on it).
pub const FAN_START: u32 = 1 << 31;

/// Vertices per span of [`VertexNormalsOperator::displace_span`] (a caller's parallel work
/// item; a multiple of 8).
pub const SPAN: usize = 4096;

/// Vertices gathered together by the vector build of [`VertexNormalsOperator::displace_span`]
/// (the lanes of a 256-bit `f64` register).
const LANES: usize = 4;

/// The fans of each span of [`SPAN`] vertices as groups of [`LANES`] vertices that have one
/// fan each, of one length and all closed or all open (lane = vertex: most vertices of a Loop
/// mesh have valence 6, so seven entries), and the span's other vertices (several fans, or
/// too few of a kind to fill a group), taken one at a time. A closed fan ends on its first
/// neighbour again: its group keeps that entry once, and the pass closes the fan with the
/// first difference it already holds (the same operations, one gather fewer). Built from
/// the fans, kept in memory, not in the model.
#[derive(Debug, Clone, Default)]
struct FanGroups {
    /// Span `s`'s groups are `span_groups[s]..span_groups[s + 1]` (#spans + 1).
    span_groups: Vec<u32>,
    /// Group `g` is `words[group_offsets[g]..group_offsets[g + 1]]` (#G + 1): its [`LANES`]
    /// vertices, then for each fan position `t` (`t = 0` the fan's first) their neighbours `t`
    /// (without the last, the first again, where `closed[g]`).
    group_offsets: Vec<usize>,
    words: Vec<u32>,
    closed: Vec<bool>,
    /// Span `s`'s other vertices are `rest[span_rest[s]..span_rest[s + 1]]` (#spans + 1).
    span_rest: Vec<u32>,
    rest: Vec<u32>,
}

/// [`FanGroups`] of the fans `fans`/`offsets` of [`VertexNormalsOperator`]; within a span,
/// groups by ascending fan length, each of vertices in ascending order.
fn fan_groups(offsets: &[u32], fans: &[u32]) -> FanGroups {
    let n = offsets.len() - 1;
    let mut g = FanGroups { span_groups: vec![0], group_offsets: vec![0], span_rest: vec![0], ..Default::default() };
    let mut by_len: Vec<Vec<u32>> = Vec::new();
    for first in (0..n).step_by(SPAN) {
        for i in first..(first + SPAN).min(n) {
            let f = &fans[offsets[i] as usize..offsets[i + 1] as usize];
            if f.len() >= 2 && f[1..].iter().all(|&e| e & FAN_START == 0) {
                // Keyed by length and closedness (`2 · len + closed`).
                let closed = f.len() >= 3 && f[f.len() - 1] == f[0] & !FAN_START;
                let key = 2 * f.len() + closed as usize;
                if by_len.len() <= key {
                    by_len.resize(key + 1, Vec::new());
                }
                by_len[key].push(i as u32);
            } else {
                g.rest.push(i as u32);
            }
        }
        for (key, vs) in by_len.iter_mut().enumerate() {
            let (len, closed) = (key / 2, key % 2 == 1);
            let mut quads = vs.chunks_exact(LANES);
            for q in &mut quads {
                g.words.extend_from_slice(q);
                for t in 0..len - closed as usize {
                    g.words.extend(q.iter().map(|&i| fans[offsets[i as usize] as usize + t] & !FAN_START));
                }
                g.group_offsets.push(g.words.len());
                g.closed.push(closed);
            }
            g.rest.extend_from_slice(quads.remainder());
            vs.clear();
        }
        g.span_groups.push((g.group_offsets.len() - 1) as u32);
        g.span_rest.push(g.rest.len() as u32);
    }
    g
}

impl VertexNormalsOperator {
    /// For `faces` (#T) over `n_vertices` vertices (validated; fewer than 2³¹ vertices).
    pub fn new(faces: &[[usize; 3]], n_vertices: usize) -> crate::Result<Self> {
        use rayon::prelude::*;
        crate::mesh::validate_faces(faces, n_vertices)?;
        // At most two entries per corner: the offsets fit in 32 bits below this.
        if n_vertices >= FAN_START as usize || faces.len() > (u32::MAX as usize) / 6 {
            return Err(crate::Error::InvalidInput(format!(
                "{} vertices and {} faces are too many for the normals operator",
                n_vertices,
                faces.len()
            )));
        }
        let mut counts = vec![0usize; n_vertices + 1];
        for t in faces {
            for &i in t {
                counts[i + 1] += 1;
            }
        }
        for i in 0..n_vertices {
            counts[i + 1] += counts[i];
        }
        // Each vertex's corners as (next, previous) neighbour, in face order.
        let mut fill = counts.clone();
        let mut corners = vec![[0u32; 2]; 3 * faces.len()];
        for t in faces {
            for k in 0..3 {
                let i = t[k];
                corners[fill[i]] = [t[(k + 1) % 3] as u32, t[(k + 2) % 3] as u32];
                fill[i] += 1;
            }
        }
        let per_vertex: Vec<Vec<u32>> = (0..n_vertices)
            .into_par_iter()
            .with_min_len(1024)
            .map(|i| fans_of(&corners[counts[i]..counts[i + 1]]))
            .collect();
        let mut offsets = Vec::with_capacity(n_vertices + 1);
        offsets.push(0u32);
        let mut fans = Vec::with_capacity(4 * faces.len());
        for f in per_vertex {
            fans.extend_from_slice(&f);
            offsets.push(fans.len() as u32);
        }
        let groups = fan_groups(&offsets, &fans);
        Ok(Self { offsets, fans, groups })
    }

    /// #V.
    pub fn n_vertices(&self) -> usize {
        self.offsets.len() - 1
    }

    /// The fans, for clients that compute normals elsewhere (the viewer's GPU path): vertex
    /// `i`'s entries are `fans[offsets[i]..offsets[i + 1]]` (#V + 1 offsets), neighbour
    /// indices, the first of each fan with [`FAN_START`] set; as [`Self::normal_at`], the
    /// normal is the normalised sum of `(p_prev − p_i) × (p_e − p_i)` over the entries `e`
    /// that are not a fan's first.
    pub fn fans(&self) -> (&[u32], &[u32]) {
        (&self.offsets, &self.fans)
    }

    /// Bytes of the operator's per-frame data (the fans, their offsets, and the fans
    /// regrouped for [`Self::displace_span`]).
    pub fn bytes(&self) -> usize {
        let g = &self.groups;
        4 * (self.offsets.len() + self.fans.len() + g.span_groups.len() + g.words.len() + g.span_rest.len() + g.rest.len()) + 8 * g.group_offsets.len() + g.closed.len()
    }

    /// Bytes of the operator that one frame of [`Self::displace_span`]'s vector build reads:
    /// the groups, and the fans and offsets of the other vertices (the plain build reads the
    /// fans, [`Self::bytes`] less the groups).
    pub fn frame_bytes(&self) -> usize {
        let g = &self.groups;
        let rest: usize = g.rest.iter().map(|&i| (self.offsets[i as usize + 1] - self.offsets[i as usize]) as usize + 2).sum();
        4 * (g.span_groups.len() + g.words.len() + g.span_rest.len() + g.rest.len() + rest) + 8 * g.group_offsets.len() + g.closed.len()
    }

    /// The unit normal of vertex `i` of `vertices` (#V, unchecked beyond the indexing);
    /// zero where its faces cancel out.
    #[inline]
    pub fn normal_at<P: Position>(&self, i: usize, vertices: &[P]) -> Vec3 {
        let p = vertices[i].xyz();
        let mut s = [0.0f64; 3];
        let mut prev = [0.0f64; 3];
        for &e in &self.fans[self.offsets[i] as usize..self.offsets[i + 1] as usize] {
            let q = vertices[(e & !FAN_START) as usize].xyz();
            let d = [q[0] - p[0], q[1] - p[1], q[2] - p[2]];
            if e & FAN_START == 0 {
                s[0] += prev[1] * d[2] - prev[2] * d[1];
                s[1] += prev[2] * d[0] - prev[0] * d[2];
                s[2] += prev[0] * d[1] - prev[1] * d[0];
            }
            prev = d;
        }
        let len = (s[0] * s[0] + s[1] * s[1] + s[2] * s[2]).sqrt();
        if len > 0.0 { [s[0] / len, s[1] / len, s[2] / len] } else { [0.0; 3] }
    }

    /// [`Self::normal_at`] with each difference and cross product in one 256-bit register
    /// (`x, y, z, 0`): the same operations in the same order, so the same bits, in about half
    /// the instructions.
    ///
    /// # Safety
    /// The running CPU must support AVX2, and `vertices.len()` must be [`Self::n_vertices`]
    /// (every fan entry is below it, by construction).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    #[inline]
    pub(crate) unsafe fn normal_at_avx2<P: Position>(&self, i: usize, vertices: &[P]) -> Vec3 {
        use std::arch::x86_64::*;
        debug_assert_eq!(vertices.len(), self.n_vertices());
        // xyz lanes (`load_xyz0`), or the padded point whole (its fourth lane zero), widened
        // to f64.
        let base = vertices.as_ptr() as *const f64;
        let base32 = vertices.as_ptr() as *const f32;
        // SAFETY (all loads): `i` and every fan entry are below `vertices.len()`; a padded
        // point is 16-byte aligned.
        let load = |j: usize| unsafe { if P::PADDED { _mm256_cvtps_pd(_mm_load_ps(base32.add(4 * j))) } else { crate::load_xyz0(base.add(3 * j)) } };
        let p = load(i);
        let mut s = _mm256_setzero_pd();
        let (mut prev_yzx, mut prev_zxy) = (s, s);
        let (a, b) = (self.offsets[i] as usize, self.offsets[i + 1] as usize);
        // SAFETY: `offsets` are within `fans`, by construction.
        for &e in unsafe { self.fans.get_unchecked(a..b) } {
            let d = _mm256_sub_pd(load((e & !FAN_START) as usize), p);
            let d_yzx = _mm256_permute4x64_pd::<0b11_00_10_01>(d);
            let d_zxy = _mm256_permute4x64_pd::<0b11_01_00_10>(d);
            if e & FAN_START == 0 {
                // prev × d = prev.yzx · d.zxy − prev.zxy · d.yzx, lane by lane.
                s = _mm256_add_pd(s, _mm256_sub_pd(_mm256_mul_pd(prev_yzx, d_zxy), _mm256_mul_pd(prev_zxy, d_yzx)));
            }
            prev_yzx = d_yzx;
            prev_zxy = d_zxy;
        }
        let mut v = [0.0f64; 4];
        // SAFETY: four f64 into a four-element array.
        unsafe { _mm256_storeu_pd(v.as_mut_ptr(), s) };
        let len = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        if len > 0.0 { [v[0] / len, v[1] / len, v[2] / len] } else { [0.0; 3] }
    }

    /// The vertices of span `span` (`i ∈ first..first + out.len()`, `first = span · SPAN`)
    /// displaced along their unit normals in `vertices` (#V, in `frame`):
    /// `out[i − first] = o + s p_i + h[i − first] · n_i` (`o`, `s`: the frame's origin and
    /// scale) with `n_i` of [`Self::normal_at`] (a vertex whose faces cancel out stays at
    /// `o + s p_i`); `out` and `h` as long as the span. Whether every coordinate written (and
    /// every `h`) is finite. This is the detail layer's per-frame pass (Eq. 4).
    ///
    /// On x86-64 CPUs with AVX2 and FMA, four vertices at a time ([`FanGroups`]): the
    /// differences and cross products of four fans in one register per coordinate, fused
    /// multiply-adds, one square root and division per four vertices, `p + (h / |s|) s`.
    /// That rounds differently from the plain build (`p + h (s / |s|)`, the bits of the
    /// straightforward per-vertex code): both are `f64`, within a few units in the last place
    /// of the normal and of `p` (tested far from the origin).
    ///
    /// `vertices` may be [`crate::Point4f`]: one aligned load a point. Two consecutive groups
    /// of one shape then go eight fans a register, their differences and cross products in
    /// `f32` (the points are `f32` already), the rest as above in `f64`.
    #[track_caller]
    pub fn displace_span<P: Position>(&self, span: usize, vertices: &[P], frame: BufferFrame, h: &[f64], out: &mut [Vec3]) -> bool {
        assert_eq!(vertices.len(), self.n_vertices(), "normals: vertex count");
        let first = span * SPAN;
        assert!(first < self.n_vertices(), "normals: span {span} past the vertices");
        let len = SPAN.min(self.n_vertices() - first);
        assert_eq!(out.len(), len, "normals: span output length");
        assert_eq!(h.len(), len, "normals: span displacement length");
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            // SAFETY: AVX2 and FMA checked just above; the lengths checked above.
            return unsafe { self.displace_span_avx2(span, vertices, frame, h, out) };
        }
        self.displace_span_portable(first, vertices, frame, h, out)
    }

    /// [`Self::displace_span`], one vertex at a time in order.
    fn displace_span_portable<P: Position>(&self, first: usize, vertices: &[P], frame: BufferFrame, h: &[f64], out: &mut [Vec3]) -> bool {
        let (origin, scale) = (frame.origin, frame.scale);
        // Stays 0 unless a coordinate is infinite or NaN (`x · 0` is then NaN): no branch per vertex.
        let mut not_finite = 0.0f64;
        for (k, (o, &d)) in out.iter_mut().zip(h).enumerate() {
            let nrm = self.normal_at(first + k, vertices);
            let q = vertices[first + k].xyz();
            let p = [scale.mul_add(q[0], origin[0]), scale.mul_add(q[1], origin[1]), scale.mul_add(q[2], origin[2])];
            *o = [p[0] + d * nrm[0], p[1] + d * nrm[1], p[2] + d * nrm[2]];
            not_finite += (o[0] * 0.0) + (o[1] * 0.0) + (o[2] * 0.0);
        }
        not_finite == 0.0
    }

    /// [`Self::displace_span`] four vertices at a time.
    ///
    /// # Safety
    /// The running CPU must support AVX2 and FMA; `vertices` has [`Self::n_vertices`]
    /// entries, `out` and `h` the span's length.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn displace_span_avx2<P: Position>(&self, span: usize, vertices: &[P], frame: BufferFrame, h: &[f64], out: &mut [Vec3]) -> bool {
        let (origin, scale) = (frame.origin, frame.scale);
        use std::arch::x86_64::*;
        let first = span * SPAN;
        let g = &self.groups;
        // xyz lanes (`load_xyz0`), or a padded point.
        let base = vertices.as_ptr() as *const f64;
        let base32 = vertices.as_ptr() as *const f32;
        // SAFETY (all loads): every vertex and fan entry of a group is below `vertices.len()`;
        // a padded point is 16-byte aligned.
        let load = |j: u32| unsafe { if P::PADDED { _mm256_cvtps_pd(_mm_load_ps(base32.add(4 * j as usize))) } else { crate::load_xyz0(base.add(3 * j as usize)) } };
        let orig = [_mm256_set1_pd(origin[0]), _mm256_set1_pd(origin[1]), _mm256_set1_pd(origin[2]), _mm256_set1_pd(scale)];
        // Four vertices' x, y, z, lane = vertex.
        let soa = |v: &[u32]| {
            let (a, b, c, d) = (load(v[0]), load(v[1]), load(v[2]), load(v[3]));
            let (t0, t1) = (_mm256_unpacklo_pd(a, b), _mm256_unpackhi_pd(a, b));
            let (t2, t3) = (_mm256_unpacklo_pd(c, d), _mm256_unpackhi_pd(c, d));
            [_mm256_permute2f128_pd::<0x20>(t0, t2), _mm256_permute2f128_pd::<0x20>(t1, t3), _mm256_permute2f128_pd::<0x31>(t0, t2)]
        };
        let zero = _mm256_setzero_pd();
        let mut bad = zero;
        let o_ptr = out.as_mut_ptr() as *mut f64;
        let (g_end, mut gi) = (g.span_groups[span + 1] as usize, g.span_groups[span] as usize);
        while gi < g_end {
            // SAFETY: the group offsets are within `words`, by construction.
            let words = unsafe { g.words.get_unchecked(g.group_offsets[gi]..g.group_offsets[gi + 1]) };
            // SAFETY: one flag a group, by construction.
            let closed = unsafe { *g.closed.get_unchecked(gi) };
            if P::PADDED && gi + 1 < g_end && g.closed[gi + 1] == closed && g.group_offsets[gi + 2] - g.group_offsets[gi + 1] == words.len() {
                // Two groups of one shape (a span's groups are sorted by it): eight fans in
                // `f32` lanes.
                let next = unsafe { g.words.get_unchecked(g.group_offsets[gi + 1]..g.group_offsets[gi + 2]) };
                // SAFETY: AVX2 and FMA (the caller's contract); both groups' entries are below
                // `vertices.len()` and their vertices in this span.
                bad = unsafe { displace_pair_f32(base32, words, next, closed, first, h, &orig, o_ptr, bad) };
                gi += 2;
                continue;
            }
            gi += 1;
            let (vs, rows) = words.split_at(LANES);
            let p = soa(vs);
            let q = soa(&rows[..LANES]);
            let d0 = [_mm256_sub_pd(q[0], p[0]), _mm256_sub_pd(q[1], p[1]), _mm256_sub_pd(q[2], p[2])];
            let mut prev = d0;
            let mut s = [zero; 3];
            // s += prev × d.
            let cross_add = |s: &mut [__m256d; 3], prev: &[__m256d; 3], d: &[__m256d; 3]| {
                s[0] = _mm256_fnmadd_pd(prev[2], d[1], _mm256_fmadd_pd(prev[1], d[2], s[0]));
                s[1] = _mm256_fnmadd_pd(prev[0], d[2], _mm256_fmadd_pd(prev[2], d[0], s[1]));
                s[2] = _mm256_fnmadd_pd(prev[1], d[0], _mm256_fmadd_pd(prev[0], d[1], s[2]));
            };
            for row in rows[LANES..].chunks_exact(LANES) {
                let q = soa(row);
                let d = [_mm256_sub_pd(q[0], p[0]), _mm256_sub_pd(q[1], p[1]), _mm256_sub_pd(q[2], p[2])];
                cross_add(&mut s, &prev, &d);
                prev = d;
            }
            if closed {
                // The fan's last neighbour is its first: the same difference, not gathered again.
                cross_add(&mut s, &prev, &d0);
            }
            // SAFETY: the group's vertices lie in this span, so they index `h` and `out`.
            bad = unsafe { displace_four(vs, first, &s, &p, h, &orig, o_ptr, bad) };
        }
        let mut lanes = [0.0f64; 4];
        // SAFETY: four f64 into a four-element array.
        unsafe { _mm256_storeu_pd(lanes.as_mut_ptr(), bad) };
        let mut not_finite = lanes[0] + lanes[1] + lanes[2] + lanes[3];
        for &i in &g.rest[g.span_rest[span] as usize..g.span_rest[span + 1] as usize] {
            let i = i as usize;
            // SAFETY: AVX2 is there (the caller's contract), `vertices` has the operator's size.
            let nrm = unsafe { self.normal_at_avx2(i, vertices) };
            let (q, d) = (vertices[i].xyz(), h[i - first]);
            let p = [scale.mul_add(q[0], origin[0]), scale.mul_add(q[1], origin[1]), scale.mul_add(q[2], origin[2])];
            let o = &mut out[i - first];
            *o = [p[0] + d * nrm[0], p[1] + d * nrm[1], p[2] + d * nrm[2]];
            not_finite += (o[0] * 0.0) + (o[1] * 0.0) + (o[2] * 0.0) + d * 0.0;
        }
        not_finite == 0.0
    }

    /// Normals of `vertices` (#V) into `out` (#V), in parallel.
    /// A vertex whose faces cancel out gets a zero normal.
    #[track_caller]
    pub fn compute_into<P: Position>(&self, vertices: &[P], out: &mut [Vec3]) {
        use rayon::prelude::*;
        assert_eq!(vertices.len(), self.n_vertices(), "normals: vertex count");
        assert_eq!(out.len(), self.n_vertices(), "normals: output length");
        out.par_iter_mut().enumerate().with_min_len(4096).for_each(|(i, n)| *n = self.normal_at(i, vertices));
    }

    /// Normals of `vertices` (#V), a new vector.
    #[track_caller]
    pub fn compute<P: Position>(&self, vertices: &[P]) -> Vec<Vec3> {
        let mut out = vec![[0.0; 3]; vertices.len()];
        self.compute_into(vertices, &mut out);
        out
    }
}

/// Four vertices `vs` of one span (from `first`) displaced: `out = o + c p + (h / |s|) s`,
/// `s` their fans' area-weighted normals and `p` their positions in the buffer's frame (x,
/// y, z registers, lane = vertex; `orig`: the frame's origin `o` and scale `c`), stored into
/// `o_ptr` (the span's output, three `f64` a vertex); `bad` gathers a
/// non-finite output or `h` (as `x · 0`).
///
/// # Safety
/// AVX2 and FMA; `vs` are four vertices of the span (indexing `h` and the output).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
#[allow(clippy::too_many_arguments)]
unsafe fn displace_four(vs: &[u32], first: usize, s: &[std::arch::x86_64::__m256d; 3], p: &[std::arch::x86_64::__m256d; 3], h: &[f64], orig: &[std::arch::x86_64::__m256d; 4], o_ptr: *mut f64, bad: std::arch::x86_64::__m256d) -> std::arch::x86_64::__m256d {
    use std::arch::x86_64::*;
    let zero = _mm256_setzero_pd();
    let len2 = _mm256_fmadd_pd(s[0], s[0], _mm256_fmadd_pd(s[1], s[1], _mm256_mul_pd(s[2], s[2])));
    let k = [vs[0] as usize - first, vs[1] as usize - first, vs[2] as usize - first, vs[3] as usize - first];
    // SAFETY: a group's vertices lie in its span, so `k` indexes `h` and `out`.
    let hv = unsafe { _mm256_setr_pd(*h.get_unchecked(k[0]), *h.get_unchecked(k[1]), *h.get_unchecked(k[2]), *h.get_unchecked(k[3])) };
    // h / |s|, and 0 where the faces cancel out (`h` still enters the finiteness check).
    let f = _mm256_and_pd(_mm256_div_pd(hv, _mm256_sqrt_pd(len2)), _mm256_cmp_pd::<_CMP_GT_OQ>(len2, zero));
    let o = [
        _mm256_fmadd_pd(f, s[0], _mm256_fmadd_pd(orig[3], p[0], orig[0])),
        _mm256_fmadd_pd(f, s[1], _mm256_fmadd_pd(orig[3], p[1], orig[1])),
        _mm256_fmadd_pd(f, s[2], _mm256_fmadd_pd(orig[3], p[2], orig[2])),
    ];
    let bad = _mm256_fmadd_pd(o[0], zero, _mm256_fmadd_pd(o[1], zero, _mm256_fmadd_pd(o[2], zero, _mm256_fmadd_pd(hv, zero, bad))));
    // Back to xyz per vertex: (x, y) pairs from the interleaved x and y, z lane by lane.
    let (xy02, xy13) = (_mm256_unpacklo_pd(o[0], o[1]), _mm256_unpackhi_pd(o[0], o[1]));
    let (z01, z23) = (_mm256_castpd256_pd128(o[2]), _mm256_extractf128_pd::<1>(o[2]));
    // SAFETY: `k` indexes `out`, three f64 a vertex.
    unsafe {
        _mm_storeu_pd(o_ptr.add(3 * k[0]), _mm256_castpd256_pd128(xy02));
        _mm_storeu_pd(o_ptr.add(3 * k[1]), _mm256_castpd256_pd128(xy13));
        _mm_storeu_pd(o_ptr.add(3 * k[2]), _mm256_extractf128_pd::<1>(xy02));
        _mm_storeu_pd(o_ptr.add(3 * k[3]), _mm256_extractf128_pd::<1>(xy13));
        _mm_store_sd(o_ptr.add(3 * k[0] + 2), z01);
        _mm_storeh_pd(o_ptr.add(3 * k[1] + 2), z01);
        _mm_store_sd(o_ptr.add(3 * k[2] + 2), z23);
        _mm_storeh_pd(o_ptr.add(3 * k[3] + 2), z23);
    }
    bad
}

/// Two groups of one shape (`a` and `b`: their words, `closed` for both) over a [`Point4f`]
/// buffer at `base32`, eight fans a register: the differences and cross products in `f32`
/// (lanes 0–3 `a`'s vertices, 4–7 `b`'s), then each group's normal length, displacement and
/// output in `f64` ([`displace_four`]). The points are `f32` already; the `f32` arithmetic
/// adds a few 2^-24 of each cross product to the normal's direction (the budget in
/// `docs/performance.md`, fifth round).
///
/// # Safety
/// AVX2 and FMA; every entry of `a` and `b` indexes the buffer (16-byte aligned points), and
/// their vertices lie in the span from `first` (indexing `h` and the output).
///
/// [`Point4f`]: crate::Point4f
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn displace_pair_f32(base32: *const f32, a: &[u32], b: &[u32], closed: bool, first: usize, h: &[f64], orig: &[std::arch::x86_64::__m256d; 4], o_ptr: *mut f64, bad: std::arch::x86_64::__m256d) -> std::arch::x86_64::__m256d {
    use std::arch::x86_64::*;
    // SAFETY (all loads): the caller's contract.
    let load = |j: u32| unsafe { _mm_load_ps(base32.add(4 * j as usize)) };
    // Eight points' x, y, z: `a`'s four in the low halves, `b`'s in the high ones.
    let soa = |u: &[u32], v: &[u32]| {
        let r0 = _mm256_set_m128(load(v[0]), load(u[0]));
        let r1 = _mm256_set_m128(load(v[1]), load(u[1]));
        let r2 = _mm256_set_m128(load(v[2]), load(u[2]));
        let r3 = _mm256_set_m128(load(v[3]), load(u[3]));
        let (t0, t1) = (_mm256_unpacklo_ps(r0, r1), _mm256_unpackhi_ps(r0, r1));
        let (t2, t3) = (_mm256_unpacklo_ps(r2, r3), _mm256_unpackhi_ps(r2, r3));
        [_mm256_shuffle_ps::<0x44>(t0, t2), _mm256_shuffle_ps::<0xEE>(t0, t2), _mm256_shuffle_ps::<0x44>(t1, t3)]
    };
    let sub = |q: &[__m256; 3], p: &[__m256; 3]| [_mm256_sub_ps(q[0], p[0]), _mm256_sub_ps(q[1], p[1]), _mm256_sub_ps(q[2], p[2])];
    let cross_add = |s: &mut [__m256; 3], prev: &[__m256; 3], d: &[__m256; 3]| {
        s[0] = _mm256_fnmadd_ps(prev[2], d[1], _mm256_fmadd_ps(prev[1], d[2], s[0]));
        s[1] = _mm256_fnmadd_ps(prev[0], d[2], _mm256_fmadd_ps(prev[2], d[0], s[1]));
        s[2] = _mm256_fnmadd_ps(prev[1], d[0], _mm256_fmadd_ps(prev[0], d[1], s[2]));
    };
    let (va, ra) = a.split_at(LANES);
    let (vb, rb) = b.split_at(LANES);
    let p = soa(va, vb);
    let d0 = sub(&soa(&ra[..LANES], &rb[..LANES]), &p);
    let mut prev = d0;
    let mut s = [_mm256_setzero_ps(); 3];
    for (u, v) in ra[LANES..].chunks_exact(LANES).zip(rb[LANES..].chunks_exact(LANES)) {
        let d = sub(&soa(u, v), &p);
        cross_add(&mut s, &prev, &d);
        prev = d;
    }
    if closed {
        cross_add(&mut s, &prev, &d0);
    }
    let lo = |x: __m256| _mm256_cvtps_pd(_mm256_castps256_ps128(x));
    let hi = |x: __m256| _mm256_cvtps_pd(_mm256_extractf128_ps::<1>(x));
    // SAFETY: both groups' vertices lie in the span (the caller's contract).
    unsafe {
        let bad = displace_four(va, first, &[lo(s[0]), lo(s[1]), lo(s[2])], &[lo(p[0]), lo(p[1]), lo(p[2])], h, orig, o_ptr, bad);
        displace_four(vb, first, &[hi(s[0]), hi(s[1]), hi(s[2])], &[hi(p[0]), hi(p[1]), hi(p[2])], h, orig, o_ptr, bad)
    }
}

/// One vertex's corners (`(next, previous)` neighbour of each incident triangle) chained
/// into fans: a triangle follows the one whose previous neighbour is its next. Every corner
/// is used exactly once, so the fans' cross products are the triangles' whatever the
/// topology; fans start at a corner no other corner leads to (a border), else anywhere.
/// Always the smallest such corner, and the smallest successor: O(k log k) for k corners
/// (a crafted model with one vertex in a million triangles must not stall its loading).
fn fans_of(corners: &[[u32; 2]]) -> Vec<u32> {
    use std::collections::{BTreeSet, HashMap};
    let k = corners.len();
    // Corners by their first neighbour (ascending), with a cursor past the used ones.
    let mut by_first: HashMap<u32, Vec<usize>> = HashMap::new();
    let mut cursor: HashMap<u32, usize> = HashMap::new();
    // How many unused corners lead to each neighbour (their second is it).
    let mut leading: HashMap<u32, usize> = HashMap::new();
    for (c, q) in corners.iter().enumerate() {
        by_first.entry(q[0]).or_default().push(c);
        *leading.entry(q[1]).or_default() += 1;
    }
    // A corner is a border start when no *other* unused corner leads to its first neighbour.
    let leads_to = |leading: &HashMap<u32, usize>, c: usize| leading.get(&corners[c][0]).copied().unwrap_or(0) - usize::from(corners[c][1] == corners[c][0]);
    let mut starts: BTreeSet<usize> = (0..k).filter(|&c| leads_to(&leading, c) == 0).collect();
    let mut used = vec![false; k];
    let mut first_unused = 0;
    let mut out = Vec::with_capacity(k + 1);
    let take = |c: usize, used: &mut Vec<bool>, leading: &mut HashMap<u32, usize>, starts: &mut BTreeSet<usize>| {
        used[c] = true;
        let v = corners[c][1];
        let n = leading.get_mut(&v).expect("counted");
        *n -= 1;
        let n = *n;
        if n <= 1 {
            if let Some(list) = by_first.get(&v) {
                for &o in list {
                    if !used[o] && n - usize::from(corners[o][1] == v) == 0 {
                        starts.insert(o);
                    }
                }
            }
        }
    };
    let mut left = k;
    while left > 0 {
        let start = loop {
            match starts.pop_first() {
                Some(c) if used[c] => continue,
                Some(c) => break c,
                None => {
                    while used[first_unused] {
                        first_unused += 1;
                    }
                    break first_unused;
                }
            }
        };
        take(start, &mut used, &mut leading, &mut starts);
        left -= 1;
        out.push(corners[start][0] | FAN_START);
        out.push(corners[start][1]);
        let mut at = corners[start][1];
        loop {
            let next = by_first.get(&at).and_then(|list| {
                let i = cursor.entry(at).or_insert(0);
                while *i < list.len() && used[list[*i]] {
                    *i += 1;
                }
                list.get(*i).copied()
            });
            let Some(c) = next else { break };
            take(c, &mut used, &mut leading, &mut starts);
            left -= 1;
            out.push(corners[c][1]);
            at = corners[c][1];
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::tests::octahedron;

    /// The straightforward chaining (quadratic), the reference of `fans_of`.
    fn fans_of_reference(corners: &[[u32; 2]]) -> Vec<u32> {
        let mut used = vec![false; corners.len()];
        let mut out = Vec::new();
        let mut left = corners.len();
        while left > 0 {
            let start = (0..corners.len())
                .find(|&c| !used[c] && !corners.iter().enumerate().any(|(o, q)| !used[o] && o != c && q[1] == corners[c][0]))
                .or_else(|| (0..corners.len()).find(|&c| !used[c]))
                .unwrap();
            used[start] = true;
            left -= 1;
            out.push(corners[start][0] | FAN_START);
            out.push(corners[start][1]);
            let mut at = corners[start][1];
            while let Some(c) = (0..corners.len()).find(|&c| !used[c] && corners[c][0] == at) {
                used[c] = true;
                left -= 1;
                out.push(corners[c][1]);
                at = corners[c][1];
            }
        }
        out
    }

    #[test]
    fn fans_equal_the_straightforward_chaining() {
        // Seeded random corner sets over few neighbours: borders, repeats, several fans.
        let mut state = 0x9e37_79b9_7f4a_7c15_u64;
        let mut next = |m: u32| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state % m as u64) as u32
        };
        for trial in 0..400 {
            let k = 1 + trial % 12;
            let m = 2 + (trial % 7) as u32;
            let corners: Vec<[u32; 2]> = (0..k).map(|_| [next(m), next(m)]).collect();
            assert_eq!(fans_of(&corners), fans_of_reference(&corners), "{corners:?}");
        }
        // A closed fan of a million corners chains in one pass.
        let n = 1_000_000u32;
        let ring: Vec<[u32; 2]> = (0..n).map(|i| [i, (i + 1) % n]).collect();
        assert_eq!(fans_of(&ring).len(), n as usize + 1);
    }

    #[test]
    fn octahedron_normals_point_along_the_vertex() {
        let m = octahedron();
        for w in [NormalWeighting::Area, NormalWeighting::Angle] {
            for (n, v) in vertex_normals(&m, w).iter().zip(m.vertices()) {
                for k in 0..3 {
                    assert!((n[k] - v[k]).abs() < 1e-12);
                }
            }
        }
    }

    #[test]
    fn angle_weighting_ignores_tessellation() {
        // A unit square in z=0 folded up along x=1 into z: the vertex at (1,0,0) sees one
        // face per side, but split the flat side into two triangles fanned at that vertex.
        // Angle weighting gives the 45° bisector either way; area weighting does not.
        let v = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.0], [1.0, 0.0, 1.0]];
        let f = vec![[0, 1, 2], [1, 3, 2], [1, 4, 3]];
        let m = TriMesh::new(v, f).unwrap();
        let n = vertex_normals(&m, NormalWeighting::Angle)[1];
        // Flat side: 45° + 45° of normal +z; the folded triangle: 90° of normal -x.
        let s = 0.5f64.sqrt();
        assert!((n[0] + s).abs() < 1e-12 && n[1].abs() < 1e-12 && (n[2] - s).abs() < 1e-12, "{n:?}");
    }
    #[test]
    fn operator_equals_area_weighting() {
        let m = octahedron();
        let moved: Vec<Vec3> = m.vertices().iter().enumerate().map(|(i, v)| [v[0] * (1.0 + 0.1 * i as f64), v[1] - 0.05 * i as f64, v[2] * 0.7]).collect();
        let op = VertexNormalsOperator::new(m.faces(), m.n_vertices()).unwrap();
        let want = vertex_normals_of(&moved, m.faces(), NormalWeighting::Area);
        for (a, b) in op.compute(&moved).iter().zip(&want) {
            for k in 0..3 {
                assert!((a[k] - b[k]).abs() < 1e-14);
            }
        }
        assert!(VertexNormalsOperator::new(&[[0, 1, 7]], 3).is_err());
    }

    /// The straightforward area-weighted normals: every face's cross product scattered to
    /// its corners, in face order (the reference of the fan gather).
    fn scattered_normals(v: &[Vec3], faces: &[[usize; 3]]) -> Vec<Vec3> {
        vertex_normals_of(v, faces, NormalWeighting::Area)
    }

    #[test]
    fn fans_match_the_scatter_on_borders_and_non_manifold_fans() {
        // A subdivided sphere (closed), the same with a cap of faces removed (a border), and
        // with a second sheet glued at one vertex and a fin on one edge (not discs).
        let sphere = crate::geodesic::tests::sphere(2);
        let (mut v, faces) = (sphere.vertices().to_vec(), sphere.faces().to_vec());
        let mut seed = 7u64;
        for q in v.iter_mut() {
            for x in q.iter_mut() {
                seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                *x = *x * 3.0 + 100.0 + 0.05 * ((seed >> 11) as f64 / (1u64 << 53) as f64 - 0.5);
            }
        }
        let open: Vec<[usize; 3]> = faces.iter().copied().filter(|t| t.iter().all(|&i| v[i][2] < 102.0)).collect();
        let mut odd = open.clone();
        let n = v.len();
        v.extend_from_slice(&[[110.0, 100.0, 100.0], [110.0, 101.0, 100.0], [99.0, 99.0, 110.0], [99.0, 102.0, 90.0]]);
        odd.push([0, n, n + 1]);
        odd.push([open[0][0], open[0][1], n + 2]);
        odd.push([open[0][1], open[0][0], n + 3]);
        for f in [&faces, &open, &odd] {
            let op = VertexNormalsOperator::new(f, v.len()).unwrap();
            let want = scattered_normals(&v, f);
            let got = op.compute(&v);
            for (i, (a, b)) in got.iter().zip(&want).enumerate() {
                for k in 0..3 {
                    assert!((a[k] - b[k]).abs() < 1e-9, "vertex {i}: {a:?} vs {b:?}");
                }
            }
            four_vertex_pass_matches_the_plain_pass(&op, &v);
            // The f32 buffer keeps unit-sized offsets at any scale (no underflow of its cross
            // products for a tiny mesh, no overflow for a huge one).
            for size in [1e-30, 1e30] {
                let scaled: Vec<Vec3> = v.iter().map(|q| q.map(|x| x * size)).collect();
                four_vertex_pass_matches_the_plain_pass(&op, &scaled);
            }
            // The vector gather gives the scalar gather's bits (an isolated vertex included).
            #[cfg(target_arch = "x86_64")]
            if std::arch::is_x86_feature_detected!("avx2") {
                for (i, a) in got.iter().enumerate() {
                    // SAFETY: AVX2 checked above; `v` has the operator's vertex count.
                    assert_eq!(unsafe { op.normal_at_avx2(i, &v) }, *a, "vertex {i}");
                }
            }
        }
    }

    /// `displace_span` (the vector build where the CPU has one) against the plain per-vertex
    /// pass over every span: within 1e-13 of the bbox, every vertex written, and a
    /// non-finite displacement reported.
    fn four_vertex_pass_matches_the_plain_pass(op: &VertexNormalsOperator, v: &[Vec3]) {
        let (lo, hi) = crate::mesh::bounding_box(v);
        let side = (0..3).map(|k| hi[k] - lo[k]).fold(0.0, f64::max);
        let h: Vec<f64> = (0..v.len()).map(|i| 0.02 * side * (((i * 7919) % 13) as f64 / 6.0 - 1.0)).collect();
        let dist = |a: usize, b: usize| (0..3).map(|k| (v[a][k] - v[b][k]).powi(2)).sum::<f64>().sqrt();
        let shortest = (0..v.len()).flat_map(|i| op.fans[op.offsets[i] as usize..op.offsets[i + 1] as usize].iter().map(move |&e| (i, (e & !FAN_START) as usize))).map(|(i, j)| dist(i, j)).filter(|&d| d > 0.0).fold(f64::INFINITY, f64::min);
        for span in 0..v.len().div_ceil(SPAN) {
            let r = span * SPAN..((span + 1) * SPAN).min(v.len());
            let mut got = vec![[f64::NAN; 3]; r.len()];
            let mut want = got.clone();
            assert!(op.displace_span(span, v, BufferFrame::IDENTITY, &h[r.clone()], &mut got));
            assert!(op.displace_span_portable(r.start, v, BufferFrame::IDENTITY, &h[r.clone()], &mut want));
            for (i, (a, b)) in got.iter().zip(&want).enumerate() {
                for k in 0..3 {
                    assert!((a[k] - b[k]).abs() <= 1e-13 * side, "vertex {}: {a:?} vs {b:?}", r.start + i);
                }
            }
            // The f32 layout relative to the bbox centre (the mesh is 100 units out): both
            // builds within the detail layer's budget of the f64 pass: 2^-25 of the side a
            // position, and the normal's direction a few 2^-24 · side / (shortest edge) (the
            // rounded points; the vector build's f32 cross products add a few 2^-24 more),
            // times the displacement; 16 for the fans' shapes.
            let frame = BufferFrame::of_points(v);
            let (o, c) = (frame.origin, frame.scale);
            let padded: Vec<crate::Point4f> = v.iter().map(|&q| crate::Position::from_xyz([(q[0] - o[0]) / c, (q[1] - o[1]) / c, (q[2] - o[2]) / c])).collect();
            let (mut got4, mut want4) = (vec![[f64::NAN; 3]; r.len()], vec![[f64::NAN; 3]; r.len()]);
            assert!(op.displace_span(span, &padded, frame, &h[r.clone()], &mut got4));
            assert!(op.displace_span_portable(r.start, &padded, frame, &h[r.clone()], &mut want4));
            for (i, ((a, b), c)) in got4.iter().zip(&want4).zip(&want).enumerate() {
                let tol = 2f64.powi(-24) * side * (1.0 + 16.0 * h[r.start + i].abs() / shortest);
                for k in 0..3 {
                    assert!((a[k] - c[k]).abs() <= tol, "f32 points, vertex {}: {a:?} vs {c:?}", r.start + i);
                    assert!((b[k] - c[k]).abs() <= tol, "f32 points (plain), vertex {}: {b:?} vs {c:?}", r.start + i);
                }
            }
            let mut bad = h[r.clone()].to_vec();
            bad[r.len() / 2] = f64::NAN;
            assert!(!op.displace_span(span, v, BufferFrame::IDENTITY, &bad, &mut got));
            assert!(!op.displace_span_portable(r.start, v, BufferFrame::IDENTITY, &bad, &mut want));
            assert!(!op.displace_span(span, &padded, frame, &bad, &mut got4));
        }
    }

    #[test]
    fn four_vertex_groups_cover_every_vertex_once_over_several_spans() {
        // 16,386 vertices (four spans), far from the origin, with a border.
        let sphere = crate::geodesic::tests::sphere(6);
        let v: Vec<Vec3> = sphere.vertices().iter().map(|q| [q[0] * 2.0 + 500.0, q[1] - 300.0, q[2] * 0.5 + 40.0]).collect();
        let open: Vec<[usize; 3]> = sphere.faces().iter().copied().filter(|t| t.iter().all(|&i| v[i][2] < 40.3)).collect();
        for f in [sphere.faces(), &open[..]] {
            let op = VertexNormalsOperator::new(f, v.len()).unwrap();
            let g = &op.groups;
            let mut seen = vec![0u32; v.len()];
            let mut closed = 0;
            for gi in 0..g.group_offsets.len() - 1 {
                let w = &g.words[g.group_offsets[gi]..g.group_offsets[gi + 1]];
                for (k, &i) in w[..LANES].iter().enumerate() {
                    seen[i as usize] += 1;
                    // The group's neighbours are the vertex's fan, in order (a closed fan
                    // without its last entry, the first again).
                    let fan: Vec<u32> = op.fans[op.offsets[i as usize] as usize..op.offsets[i as usize + 1] as usize].iter().map(|&e| e & !FAN_START).collect();
                    let mut col: Vec<u32> = w[LANES..].chunks_exact(LANES).map(|row| row[k]).collect();
                    if g.closed[gi] {
                        col.push(col[0]);
                        closed += 1;
                    }
                    assert_eq!(fan, col, "vertex {i}");
                }
            }
            g.rest.iter().for_each(|&i| seen[i as usize] += 1);
            assert!(seen.iter().all(|&c| c == 1));
            // Most vertices are interior, their fans closed, in groups.
            assert!(closed > v.len() / 2, "{closed} of {} vertices in closed groups", v.len());
            four_vertex_pass_matches_the_plain_pass(&op, &v);
        }
    }
}
