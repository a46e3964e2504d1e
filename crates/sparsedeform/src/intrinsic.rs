//! The intrinsic Delaunay triangulation of a mesh, by edge flips (Bobenko & Springborn 2007;
//! Sharp, Soliman & Crane 2019, "Navigating intrinsic triangulations").
//!
//! The same vertices and the same surface, but triangles re-chosen by their edge lengths
//! alone: an interior edge whose two opposite angles sum to more than π is replaced by the
//! other diagonal of its two triangles, laid out flat, until none is left. The cotangent
//! weights of the result are all non-negative, which is what the heat method needs on meshes
//! with long sliver triangles: on the extrinsic triangulation their negative weights make
//! the heat flow oscillate and the distances break down. Only lengths are kept (an edge of
//! the result is a geodesic segment across the original triangles, not a straight line), so
//! everything computed on it uses per-triangle 2D layouts.
//!
//! Edges that are on the boundary, non-manifold, between inconsistently oriented triangles or
//! beside a triangle of zero area are never flipped.

use crate::{Error, Result, TriMesh};
use faer::sparse::{SparseColMat, Triplet};

/// An intrinsic triangulation: triangles over the mesh's vertices and a length per edge.
pub struct IntrinsicTriangulation {
    n_vertices: usize,
    /// Triangles as vertex triples, oriented like the mesh's.
    faces: Vec<[usize; 3]>,
    /// Per triangle the edge opposite each corner (an index into `lengths`).
    face_edges: Vec<[usize; 3]>,
    /// Per edge its length.
    lengths: Vec<f64>,
    flips: usize,
}

impl IntrinsicTriangulation {
    /// The intrinsic Delaunay triangulation of `mesh` (its own triangles where they already
    /// are Delaunay).
    pub fn delaunay(mesh: &TriMesh) -> Self {
        let v = mesh.vertices();
        let edges = mesh.edges();
        let lengths: Vec<f64> = edges.iter().map(|&[a, b]| (0..3).map(|k| (v[a][k] - v[b][k]).powi(2)).sum::<f64>().sqrt()).collect();
        let faces = mesh.faces().to_vec();
        let mut face_edges = Vec::with_capacity(faces.len());
        // Per edge the (triangle, corner) pairs it is opposite to.
        let mut incident: Vec<Vec<(usize, usize)>> = vec![Vec::new(); edges.len()];
        for (f, t) in faces.iter().enumerate() {
            let mut fe = [0; 3];
            for k in 0..3 {
                let e = edges.binary_search(&crate::mesh::sorted_edge(t[(k + 1) % 3], t[(k + 2) % 3])).expect("a face edge is an edge");
                fe[k] = e;
                incident[e].push((f, k));
            }
            face_edges.push(fe);
        }
        let mut tri = Self { n_vertices: mesh.n_vertices(), faces, face_edges, lengths, flips: 0 };
        let mut queue: Vec<usize> = (0..edges.len()).collect();
        let mut queued = vec![true; edges.len()];
        // Delaunay flipping terminates; the cap only guards against round-off cycling.
        let cap = 64 * edges.len() + 1024;
        while let Some(e) = queue.pop() {
            queued[e] = false;
            if tri.flips >= cap {
                break;
            }
            if let Some(touched) = tri.flip_if_not_delaunay(e, &mut incident) {
                for t in touched {
                    if !queued[t] {
                        queued[t] = true;
                        queue.push(t);
                    }
                }
            }
        }
        tri
    }

    /// The triangles, #T (the mesh's count).
    pub fn faces(&self) -> &[[usize; 3]] {
        &self.faces
    }

    /// How many edges were flipped.
    pub fn flips(&self) -> usize {
        self.flips
    }

    /// The lengths of triangle `f`'s sides, the one opposite each corner.
    pub fn side_lengths(&self, f: usize) -> [f64; 3] {
        let fe = &self.face_edges[f];
        [self.lengths[fe[0]], self.lengths[fe[1]], self.lengths[fe[2]]]
    }

    /// Triangle `f` laid out in the plane: corner 0 at the origin, corner 1 on the x axis,
    /// corner 2 above it; `None` for a triangle of zero area (or lengths that break the
    /// triangle inequality).
    pub fn layout(&self, f: usize) -> Option<[[f64; 2]; 3]> {
        let l = self.side_lengths(f);
        let [l0, l1, l2] = l;
        // l2 = |q0 q1|, l1 = |q0 q2|, l0 = |q1 q2|; the height from the same area the
        // cotangents use, so both agree on what is degenerate.
        let a = area(l);
        if !(l2 > 0.0 && a > 0.0) {
            return None;
        }
        let x = (l2 * l2 + l1 * l1 - l0 * l0) / (2.0 * l2);
        Some([[0.0, 0.0], [l2, 0.0], [x, 2.0 * a / l2]])
    }

    /// The cotangent Laplacian (positive semi-definite: `L_ii = Σ_j w_ij`, `L_ij = −w_ij`,
    /// `w_ij` half the sum of the cotangents opposite the edge), #V × #V. Interior edges of
    /// a Delaunay triangulation have `w ≥ 0`; the edges no flip can change (a border edge
    /// facing an obtuse angle, a non-manifold one) may not, so every weight is clamped at 0
    /// and the heat operator stays an M-matrix.
    pub fn laplacian(&self) -> Result<SparseColMat<usize, f64>> {
        let mut w = vec![0.0; self.lengths.len()];
        let mut ends = vec![[0usize; 2]; self.lengths.len()];
        for (f, t) in self.faces.iter().enumerate() {
            let cot = self.cotangents(f);
            for k in 0..3 {
                let e = self.face_edges[f][k];
                w[e] += 0.5 * cot[k];
                ends[e] = [t[(k + 1) % 3], t[(k + 2) % 3]];
            }
        }
        let mut trip = Vec::with_capacity(4 * w.len());
        for (&[i, j], &x) in ends.iter().zip(&w) {
            let x = x.max(0.0);
            trip.push(Triplet::new(i, j, -x));
            trip.push(Triplet::new(j, i, -x));
            trip.push(Triplet::new(i, i, x));
            trip.push(Triplet::new(j, j, x));
        }
        let n = self.n_vertices;
        SparseColMat::try_new_from_triplets(n, n, &trip).map_err(|e| Error::Numerical(format!("Laplacian assembly: {e:?}")))
    }

    /// The barycentric lumped mass: a third of each incident triangle's area, #V.
    pub fn lumped_mass(&self) -> Vec<f64> {
        let mut m = vec![0.0; self.n_vertices];
        for (f, t) in self.faces.iter().enumerate() {
            let a = area(self.side_lengths(f));
            for &i in t {
                m[i] += a / 3.0;
            }
        }
        m
    }

    /// The cotangent of each corner of triangle `f` (0 for a triangle of zero area).
    pub fn cotangents(&self, f: usize) -> [f64; 3] {
        let l = self.side_lengths(f);
        let a = area(l);
        if !(a > 0.0) {
            return [0.0; 3];
        }
        let c = |k: usize| {
            let (o, p, q) = (l[k], l[(k + 1) % 3], l[(k + 2) % 3]);
            (p * p + q * q - o * o) / (4.0 * a)
        };
        [c(0), c(1), c(2)]
    }

    /// Flips edge `e` if it is interior, flippable and not Delaunay; returns the four edges
    /// around it (to check again) when it did.
    fn flip_if_not_delaunay(&mut self, e: usize, incident: &mut [Vec<(usize, usize)>]) -> Option<[usize; 4]> {
        let &[(f1, c1), (f2, c2)] = incident[e].as_slice() else { return None };
        let (t1, t2) = (self.faces[f1], self.faces[f2]);
        let (c, a, b) = (t1[c1], t1[(c1 + 1) % 3], t1[(c1 + 2) % 3]);
        let d = t2[c2];
        // Consistent orientation: the edge runs a → b in one triangle and b → a in the other.
        if t2[(c2 + 1) % 3] != b || t2[(c2 + 2) % 3] != a || c == d {
            return None;
        }
        let (fe1, fe2) = (self.face_edges[f1], self.face_edges[f2]);
        let (e_bc, e_ca) = (fe1[(c1 + 1) % 3], fe1[(c1 + 2) % 3]);
        let (e_ad, e_db) = (fe2[(c2 + 1) % 3], fe2[(c2 + 2) % 3]);
        let l = &self.lengths;
        let (l_ab, l_bc, l_ca, l_ad, l_db) = (l[e], l[e_bc], l[e_ca], l[e_ad], l[e_db]);
        let (a1, a2) = (area([l_ab, l_bc, l_ca]), area([l_ab, l_ad, l_db]));
        if !(a1 > 0.0 && a2 > 0.0) {
            return None;
        }
        let cot_c = (l_ca * l_ca + l_bc * l_bc - l_ab * l_ab) / (4.0 * a1);
        let cot_d = (l_ad * l_ad + l_db * l_db - l_ab * l_ab) / (4.0 * a2);
        if cot_c + cot_d >= -1e-12 {
            return None;
        }
        // The two triangles laid out on either side of a b: the new edge is |c d|.
        let xc = (l_ab * l_ab + l_ca * l_ca - l_bc * l_bc) / (2.0 * l_ab);
        let yc = (l_ca * l_ca - xc * xc).max(0.0).sqrt();
        let xd = (l_ab * l_ab + l_ad * l_ad - l_db * l_db) / (2.0 * l_ab);
        let yd = -(l_ad * l_ad - xd * xd).max(0.0).sqrt();
        let l_cd = ((xc - xd).powi(2) + (yc - yd).powi(2)).sqrt();
        if !(l_cd > 0.0 && l_cd.is_finite()) {
            return None;
        }
        // (c, a, b) + (d, b, a) → (c, a, d) + (d, b, c), the same orientation.
        self.faces[f1] = [c, a, d];
        self.face_edges[f1] = [e_ad, e, e_ca];
        self.faces[f2] = [d, b, c];
        self.face_edges[f2] = [e_bc, e, e_db];
        self.lengths[e] = l_cd;
        incident[e] = vec![(f1, 1), (f2, 1)];
        let mut moved = |edge: usize, from: (usize, usize), to: (usize, usize)| {
            if let Some(x) = incident[edge].iter_mut().find(|x| **x == from) {
                *x = to;
            }
        };
        moved(e_ad, (f2, (c2 + 1) % 3), (f1, 0));
        moved(e_ca, (f1, (c1 + 2) % 3), (f1, 2));
        moved(e_bc, (f1, (c1 + 1) % 3), (f2, 0));
        moved(e_db, (f2, (c2 + 2) % 3), (f2, 2));
        self.flips += 1;
        Some([e_ad, e_ca, e_bc, e_db])
    }
}

/// A triangle's area from its side lengths (Heron, in the stable ordering); 0 when they
/// break the triangle inequality.
fn area(l: [f64; 3]) -> f64 {
    let mut s = l;
    s.sort_unstable_by(|x, y| y.total_cmp(x));
    let [a, b, c] = s;
    let p = (a + (b + c)) * (c - (a - b)) * (c + (a - b)) * (a + (b - c));
    if p > 0.0 {
        0.25 * p.sqrt()
    } else {
        0.0
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::geodesic::tests::{grid, sphere};
    use crate::laplacian::{cotangent_laplacian, lumped_mass};

    /// A flat sheared grid of parallelograms, row `j` shifted by `0.9 j` and raised by
    /// `rise · j`, each split along its long diagonal: every interior diagonal faces two
    /// obtuse angles, so the extrinsic cotangent weights go negative.
    pub(crate) fn sheared(nx: usize, ny: usize, rise: f64) -> TriMesh {
        let v = (0..nx * ny).map(|k| {
            let (i, j) = ((k % nx) as f64, (k / nx) as f64);
            [i + 0.9 * j, rise * j, 0.0]
        });
        let mut f = Vec::new();
        for j in 0..ny - 1 {
            for i in 0..nx - 1 {
                let (a, b, c, d) = (j * nx + i, j * nx + i + 1, (j + 1) * nx + i + 1, (j + 1) * nx + i);
                f.push([a, b, c]);
                f.push([a, c, d]);
            }
        }
        TriMesh::new(v.collect(), f).unwrap()
    }

    #[test]
    fn a_delaunay_mesh_is_left_as_it_is() {
        for m in [sphere(3), grid(9)] {
            let t = IntrinsicTriangulation::delaunay(&m);
            assert_eq!(t.flips(), 0);
            assert_eq!(t.faces(), m.faces());
            let (a, b) = (t.laplacian().unwrap().to_dense(), cotangent_laplacian(&m).unwrap().to_dense());
            assert!((0..m.n_vertices()).all(|i| (0..m.n_vertices()).all(|j| (a[(i, j)] - b[(i, j)]).abs() < 1e-12)));
            let (ma, mb) = (t.lumped_mass(), lumped_mass(&m));
            assert!(ma.iter().zip(&mb).all(|(x, y)| (x - y).abs() < 1e-12));
        }
    }

    #[test]
    fn slivers_are_flipped_to_non_negative_weights_keeping_the_area() {
        let m = sheared(10, 6, 0.1);
        let extrinsic = cotangent_laplacian(&m).unwrap().to_dense();
        let n = m.n_vertices();
        assert!((0..n).any(|i| (0..n).any(|j| i != j && extrinsic[(i, j)] > 1e-9)), "the test mesh has negative weights");
        let t = IntrinsicTriangulation::delaunay(&m);
        assert!(t.flips() > 0);
        // The flipping reached a Delaunay triangulation: before any clamping, every edge
        // between two triangles has a non-negative weight.
        let mut weight = vec![0.0; t.lengths.len()];
        let mut faces_of = vec![0; t.lengths.len()];
        for f in 0..t.faces().len() {
            let cot = t.cotangents(f);
            for k in 0..3 {
                weight[t.face_edges[f][k]] += 0.5 * cot[k];
                faces_of[t.face_edges[f][k]] += 1;
            }
        }
        assert!(weight.iter().zip(&faces_of).all(|(&w, &c)| c != 2 || w >= -1e-9), "a non-Delaunay interior edge is left");
        assert!(faces_of.contains(&2) && faces_of.iter().all(|&c| c == 1 || c == 2));
        let l = t.laplacian().unwrap().to_dense();
        for i in 0..n {
            assert!(((0..n).map(|j| l[(i, j)]).sum::<f64>()).abs() < 1e-9, "row {i} does not kill constants");
        }
        // A flat strip stays flat: the total area, and every triangle's layout, are intact.
        let total: f64 = t.lumped_mass().iter().sum();
        let extrinsic_total: f64 = m.face_areas().iter().sum();
        assert!((total - extrinsic_total).abs() < 1e-9 * extrinsic_total);
        assert!((0..t.faces().len()).all(|f| t.layout(f).is_some()));
        // On a flat mesh an intrinsic edge is a straight segment: its length is the distance.
        for f in 0..t.faces().len() {
            let tri = t.faces()[f];
            let l = t.side_lengths(f);
            for k in 0..3 {
                let (p, q) = (m.vertices()[tri[(k + 1) % 3]], m.vertices()[tri[(k + 2) % 3]]);
                let d = ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt();
                assert!((l[k] - d).abs() < 1e-9, "{} vs {d}", l[k]);
            }
        }
    }
}
