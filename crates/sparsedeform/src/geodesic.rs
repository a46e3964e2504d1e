//! Geodesic distance on a triangle mesh by the heat method (Crane, Weischedel & Wardetzky
//! 2013), with both sparse Cholesky factorisations computed once per mesh.
//!
//! Exposed to Python as `Geodesic(...).distance(method="heat")`. The operators are built on
//! the **intrinsic Delaunay triangulation** ([`crate::intrinsic`]), whose cotangent weights
//! are non-negative (border weights clamped), so the heat operator is an M-matrix: on the
//! extrinsic triangulation the negative weights of sliver triangles made the heat flow
//! oscillate, and on the shared horse, face and samba meshes 7–98% of the vertices came out
//! nearer than their straight-line distance from the source; now 0.5–11% (docs/method-notes.md). Where no
//! heat arrives (underflow, another component) the distance continues along the edges.
//! The model's control sets and farthest-point sampling use edge-path distances
//! ([`crate::local_controls::edge_path_distances`]), which never break down.

use crate::intrinsic::IntrinsicTriangulation;
use crate::local_controls::{dijkstra_from, edge_graph};
use crate::{Error, Result, TriMesh};
use faer::linalg::solvers::SolveCore;
use faer::sparse::linalg::solvers::{Llt, SymbolicLlt};
use faer::sparse::{SparseColMat, Triplet};
use faer::{Conj, Mat, Side};
use nalgebra::Vector2;

/// A mesh prepared for repeated geodesic-distance queries.
pub struct HeatGeodesic {
    mesh: TriMesh,
    /// Factor of `M + t·L` (heat flow for time `t`).
    heat: Llt<usize, f64>,
    /// Factor of `L + ε·M` (Poisson step; `ε` removes the constant null space).
    poisson: Llt<usize, f64>,
    /// The intrinsic Delaunay triangles the operators are built on (the mesh's own where
    /// they already are Delaunay), #T.
    faces: Vec<[usize; 3]>,
    /// Per triangle and corner: the cotangent of the corner's angle, #T × 3.
    cot: Vec<[f64; 3]>,
    /// Per triangle its corners laid out in the plane, #T × 3 (zero for zero area).
    corners: Vec<[Vector2<f64>; 3]>,
    /// Per triangle: `rot90(e_k) / (2A)` for the edge opposite each corner (in the layout),
    /// the gradient of corner `k`'s hat function, #T × 3.
    grad_basis: Vec<[Vector2<f64>; 3]>,
    /// The mesh's edges as weighted adjacency lists, for the far field.
    edges: Vec<Vec<(usize, f64)>>,
}

/// Options of [`HeatGeodesic::new`].
#[derive(Debug, Clone, Copy)]
pub struct HeatOptions {
    /// Heat time as a multiple of the squared mean edge length (the paper's `m`, default 1).
    pub time_factor: f64,
}

impl Default for HeatOptions {
    fn default() -> Self {
        Self { time_factor: 1.0 }
    }
}

impl HeatGeodesic {
    /// Builds and factorises both operators for `mesh`.
    pub fn new(mesh: &TriMesh, options: HeatOptions) -> Result<Self> {
        if !(options.time_factor > 0.0 && options.time_factor.is_finite()) {
            return Err(Error::InvalidInput(format!("heat time factor must be positive, got {}", options.time_factor)));
        }
        if mesh.face_areas().iter().sum::<f64>() <= 0.0 {
            return Err(Error::InvalidInput("the mesh has zero area: geodesic distance is undefined".into()));
        }
        let h = mesh.mean_edge_length();
        let t = options.time_factor * h * h;
        // On the intrinsic Delaunay triangulation: no negative cotangent weights, so the heat
        // flow stays monotone across sliver triangles.
        let tri = IntrinsicTriangulation::delaunay(mesh);
        let lap = tri.laplacian()?;
        let mass = tri.lumped_mass();
        let n = mesh.n_vertices();
        if let Some(i) = mass.iter().position(|&m| m <= 0.0) {
            return Err(Error::InvalidInput(format!(
                "vertex {i} belongs to no triangle of positive area: geodesic distance is undefined there"
            )));
        }
        // ε·M regularises the Poisson step; scaled by L's mean diagonal and M's mean so it
        // is the same relative shift at any mesh scale.
        let mean_mass = mass.iter().sum::<f64>() / n as f64;
        let eps = 1e-8 * lap_scale(&lap, n) / mean_mass;
        let shifted = |scale_l: f64, diag: &dyn Fn(usize) -> f64| -> Result<SparseColMat<usize, f64>> {
            let mut trip: Vec<Triplet<usize, usize, f64>> = Vec::with_capacity(lap.compute_nnz() + n);
            for j in 0..n {
                for (i, val) in lap.row_idx_of_col(j).zip(lap.val_of_col(j)) {
                    trip.push(Triplet::new(i, j, scale_l * val));
                }
                trip.push(Triplet::new(j, j, diag(j)));
            }
            SparseColMat::try_new_from_triplets(n, n, &trip).map_err(|e| Error::Numerical(format!("assembly: {e:?}")))
        };
        let heat_m = shifted(t, &|j| mass[j])?;
        let poisson_m = shifted(1.0, &|j| eps * mass[j])?;
        let symbolic = SymbolicLlt::try_new(heat_m.symbolic(), Side::Lower)
            .map_err(|e| Error::Numerical(format!("symbolic Cholesky: {e:?}")))?;
        let heat = Llt::try_new_with_symbolic(symbolic.clone(), heat_m.as_ref(), Side::Lower)
            .map_err(|e| Error::Numerical(format!("Cholesky of the heat operator: {e:?}")))?;
        let poisson = Llt::try_new_with_symbolic(symbolic, poisson_m.as_ref(), Side::Lower)
            .map_err(|e| Error::Numerical(format!("Cholesky of the Laplacian (is the mesh degenerate?): {e:?}")))?;

        let nf = tri.faces().len();
        let (mut cot, mut corners, mut grad_basis) = (Vec::with_capacity(nf), Vec::with_capacity(nf), Vec::with_capacity(nf));
        for f in 0..nf {
            let mut q = [Vector2::zeros(); 3];
            let mut g = [Vector2::zeros(); 3];
            if let Some(layout) = tri.layout(f) {
                q = layout.map(|x| Vector2::new(x[0], x[1]));
                let two_a = (q[1] - q[0]).perp(&(q[2] - q[0]));
                for k in 0..3 {
                    // ∇ of the hat function of corner k: the edge opposite k turned a quarter
                    // inwards, over 2A (the layout is counter-clockwise).
                    let e = q[(k + 2) % 3] - q[(k + 1) % 3];
                    g[k] = Vector2::new(-e.y, e.x) / two_a;
                }
            }
            cot.push(tri.cotangents(f));
            corners.push(q);
            grad_basis.push(g);
        }
        let edges = edge_graph(mesh, &[], "source vertex")?;
        Ok(Self { mesh: mesh.clone(), heat, poisson, faces: tri.faces().to_vec(), cot, corners, grad_basis, edges })
    }

    pub fn mesh(&self) -> &TriMesh {
        &self.mesh
    }

    /// Geodesic distance from the nearest of `sources` (vertex indices) to every vertex, #V.
    pub fn distance(&self, sources: &[usize]) -> Result<Vec<f64>> {
        let n = self.mesh.n_vertices();
        if sources.is_empty() {
            return Err(Error::InvalidInput("geodesic distance needs at least one source vertex".into()));
        }
        if let Some(&index) = sources.iter().find(|&&s| s >= n) {
            return Err(Error::IndexOutOfRange { what: "source vertex", index, len: n });
        }
        // 1. Heat flow: (M + tL) u = δ_sources.
        let mut u = Mat::<f64>::zeros(n, 1);
        for &s in sources {
            u[(s, 0)] = 1.0;
        }
        self.heat.solve_in_place_with_conj(Conj::No, u.as_mut());
        // 2. Normalised negative gradient per triangle, 3. its integrated divergence.
        let mut div = Mat::<f64>::zeros(n, 1);
        for (((t, g), c), q) in self.faces.iter().zip(&self.grad_basis).zip(&self.cot).zip(&self.corners) {
            let grad = g[0] * u[(t[0], 0)] + g[1] * u[(t[1], 0)] + g[2] * u[(t[2], 0)];
            let len = grad.norm();
            if len == 0.0 {
                continue;
            }
            let x = -grad / len;
            for k in 0..3 {
                let (k1, k2) = ((k + 1) % 3, (k + 2) % 3);
                // ½ Σ cot θ₁ (e₁·X) + cot θ₂ (e₂·X), e from vertex k, θ opposite e.
                let e1 = q[k1] - q[k];
                let e2 = q[k2] - q[k];
                div[(t[k], 0)] += 0.5 * (c[k2] * e1.dot(&x) + c[k1] * e2.dot(&x));
            }
        }
        // 4. Poisson: Δφ = ∇·X with Δ = −L, i.e. L φ = −div.
        for i in 0..n {
            div[(i, 0)] = -div[(i, 0)];
        }
        self.poisson.solve_in_place_with_conj(Conj::No, div.as_mut());
        let base = sources.iter().map(|&s| div[(s, 0)]).fold(f64::INFINITY, f64::min);
        let mut d: Vec<f64> = (0..n).map(|i| (div[(i, 0)] - base).max(0.0)).collect();
        if let Some(index) = d.iter().position(|x| !x.is_finite()) {
            return Err(Error::NonFinite { what: "geodesic distance", index });
        }
        // 5. Where no heat arrived (it underflowed to 0 or to subnormals, or the vertex is on
        // another component) the heat method says nothing: those vertices continue the others'
        // distances along the edges (`+∞` on another component).
        let trusted: Vec<bool> = (0..n).map(|i| u[(i, 0)] >= f64::MIN_POSITIVE).collect();
        if trusted.iter().any(|&t| !t) {
            for (x, &t) in d.iter_mut().zip(&trusted) {
                if !t {
                    *x = f64::INFINITY;
                }
            }
            dijkstra_from(&self.edges, &mut d, &trusted);
        }
        Ok(d)
    }
}

/// The mean diagonal of `L`, so the regularisation scales with the mesh.
fn lap_scale(lap: &SparseColMat<usize, f64>, n: usize) -> f64 {
    let mut s = 0.0;
    for j in 0..n {
        for (i, val) in lap.row_idx_of_col(j).zip(lap.val_of_col(j)) {
            if i == j {
                s += val;
            }
        }
    }
    s / n as f64
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::loop_subdivision::LoopSubdivision;
    use crate::mesh::tests::octahedron;

    /// A unit sphere: the octahedron subdivided `levels` times, projected to radius 1.
    pub(crate) fn sphere(levels: usize) -> TriMesh {
        let o = octahedron();
        let s = LoopSubdivision::new(o.faces(), o.n_vertices(), levels).unwrap();
        let v = s.apply(o.vertices()).into_iter().map(|q| {
            let r = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2]).sqrt();
            [q[0] / r, q[1] / r, q[2] / r]
        }).collect();
        TriMesh::new(v, s.fine_faces().to_vec()).unwrap()
    }

    /// A flat `n × n` grid on [0, 1]², vertex `(i, j)` at index `j·n + i`.
    pub(crate) fn grid(n: usize) -> TriMesh {
        let v = (0..n * n).map(|k| [(k % n) as f64 / (n - 1) as f64, (k / n) as f64 / (n - 1) as f64, 0.0]).collect();
        let mut f = Vec::new();
        for j in 0..n - 1 {
            for i in 0..n - 1 {
                let a = j * n + i;
                // Alternate the diagonal so the grid has no preferred direction.
                if (i + j) % 2 == 0 {
                    f.push([a, a + 1, a + n + 1]);
                    f.push([a, a + n + 1, a + n]);
                } else {
                    f.push([a, a + 1, a + n]);
                    f.push([a + 1, a + n + 1, a + n]);
                }
            }
        }
        TriMesh::new(v, f).unwrap()
    }

    /// Mean relative error over vertices farther than `skip` from the source.
    fn mean_relative_error(d: &[f64], exact: &[f64], skip: f64) -> f64 {
        let pairs: Vec<f64> = d.iter().zip(exact).filter(|(_, &e)| e > skip).map(|(g, e)| (g - e).abs() / e).collect();
        pairs.iter().sum::<f64>() / pairs.len() as f64
    }

    #[test]
    fn sphere_matches_great_circle_distance() {
        let m = sphere(5);
        let g = HeatGeodesic::new(&m, HeatOptions::default()).unwrap();
        let src = 4; // (0, 0, 1)
        let d = g.distance(&[src]).unwrap();
        let exact: Vec<f64> = m.vertices().iter().map(|q| q[2].clamp(-1.0, 1.0).acos()).collect();
        let err = mean_relative_error(&d, &exact, 0.1);
        assert!(err < 0.02, "mean relative error {err}");
        let max_abs = d.iter().zip(&exact).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        assert!(max_abs < 0.02 * std::f64::consts::PI, "max error {max_abs}");
        assert_eq!(d[src], 0.0);
    }

    #[test]
    fn plane_matches_euclidean_distance() {
        let n = 41;
        let m = grid(n);
        let g = HeatGeodesic::new(&m, HeatOptions::default()).unwrap();
        let src = (n / 2) * n + n / 2;
        let d = g.distance(&[src]).unwrap();
        let c = m.vertices()[src];
        let exact: Vec<f64> = m.vertices().iter().map(|q| ((q[0] - c[0]).powi(2) + (q[1] - c[1]).powi(2)).sqrt()).collect();
        let err = mean_relative_error(&d, &exact, 0.1);
        assert!(err < 0.02, "mean relative error {err}");
    }

    #[test]
    fn multiple_sources_give_the_nearest() {
        let m = grid(21);
        let g = HeatGeodesic::new(&m, HeatOptions::default()).unwrap();
        let (a, b) = (0, 21 * 21 - 1);
        let (da, db, dab) = (g.distance(&[a]).unwrap(), g.distance(&[b]).unwrap(), g.distance(&[a, b]).unwrap());
        let worst = (0..dab.len()).map(|i| (dab[i] - da[i].min(db[i])).abs()).fold(0.0, f64::max);
        // Near the cut locus between the sources the heat gradient turns over, so the
        // match is looser there than for one source: 5% of the grid's diagonal.
        assert!(worst < 0.05 * 2f64.sqrt(), "{worst}");
        assert!(matches!(g.distance(&[999]), Err(Error::IndexOutOfRange { .. })));
        assert!(g.distance(&[]).is_err());
    }

    #[test]
    fn sliver_triangles_do_not_break_the_distance() {
        // Flat, so the geodesic distance is the straight line. On these slivers the extrinsic
        // cotangent weights are negative; the intrinsic Delaunay operators are not.
        let m = crate::intrinsic::tests::sheared(40, 20, 0.3);
        let g = HeatGeodesic::new(&m, HeatOptions::default()).unwrap();
        let src = 10 * 40 + 20;
        let d = g.distance(&[src]).unwrap();
        let c = m.vertices()[src];
        let exact: Vec<f64> = m.vertices().iter().map(|q| ((q[0] - c[0]).powi(2) + (q[1] - c[1]).powi(2)).sqrt()).collect();
        // Beyond a few cells from the source (the heat method smooths near it). Without the
        // flips the mean error here is 79%.
        let err = mean_relative_error(&d, &exact, 5.0);
        assert!(err < 0.03, "mean relative error {err}");
        let worst = d.iter().zip(&exact).filter(|(_, &e)| e > 5.0).map(|(a, e)| a / e).fold(f64::INFINITY, f64::min);
        assert!(worst > 0.95, "a vertex at {worst} of its straight-line distance");
    }

    #[test]
    fn another_component_is_unreachable() {
        let a = grid(6);
        let n = a.n_vertices();
        let mut v = a.vertices().to_vec();
        v.extend(a.vertices().iter().map(|q| [q[0] + 5.0, q[1], q[2]]));
        let mut f = a.faces().to_vec();
        f.extend(a.faces().iter().map(|t| [t[0] + n, t[1] + n, t[2] + n]));
        let m = TriMesh::new(v, f).unwrap();
        let d = HeatGeodesic::new(&m, HeatOptions::default()).unwrap().distance(&[0]).unwrap();
        assert!(d[..n].iter().all(|x| x.is_finite()) && d[n..].iter().all(|x| x.is_infinite()));
    }

    #[test]
    fn scale_invariant() {
        // Distances scale with the mesh (libigl-style: 1e-4 and 1e4 still work).
        let m = sphere(3);
        let d1 = HeatGeodesic::new(&m, HeatOptions::default()).unwrap().distance(&[0]).unwrap();
        for s in [1e-4, 1e4] {
            let scaled = m.with_vertices(m.vertices().iter().map(|q| [q[0] * s, q[1] * s, q[2] * s]).collect()).unwrap();
            let ds = HeatGeodesic::new(&scaled, HeatOptions::default()).unwrap().distance(&[0]).unwrap();
            for (a, b) in d1.iter().zip(&ds) {
                assert!((a * s - b).abs() < 1e-6 * s, "{a} vs {b}/{s}");
            }
        }
    }
}
