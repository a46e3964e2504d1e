//! `sparsedeform._core`: thin PyO3 bindings of the core crate.
//!
//! Only conversions live here: numpy arrays in and out, the GIL released around work that
//! takes time, and the core's `Error` mapped one-to-one onto `sparsedeform.errors`. The
//! Python package coerces dtypes and layouts before calling in.

use numpy::{IntoPyArray, PyArray1, PyArray2, PyArray3, PyReadonlyArray1, PyReadonlyArray2, PyReadonlyArray3};
use pyo3::types::{PyBytes, PyDict};
use pyo3::prelude::*;
use sparsedeform::farthest_point::farthest_points;
use sparsedeform::geodesic::{HeatGeodesic, HeatOptions};
use sparsedeform::loop_subdivision::LoopSubdivision;
use sparsedeform::normals::{vertex_normals as core_vertex_normals, NormalWeighting};
use sparsedeform::rigid_alignment::{rigid_alignment, AlignOptions};
use sparsedeform::kcca::KccaOptions;
use sparsedeform::model::{Method, Model as CoreModel, ModelOptions};
use sparsedeform::{Error, TriMesh, Vec3};
use sparsedeform::detail_layer::{DetailMesh, DetailMode, DetailOptions, DetailSource};
use sparsedeform::taubin_smoothing::TaubinOptions;

pyo3::import_exception!(sparsedeform.errors, InputError);
pyo3::import_exception!(sparsedeform.errors, FormatError);
pyo3::import_exception!(sparsedeform.errors, NumericalError);

fn to_py(e: Error) -> PyErr {
    let msg = e.to_string();
    match e {
        Error::Numerical(_) => NumericalError::new_err(msg),
        Error::Format(_) => FormatError::new_err(msg),
        Error::ShapeMismatch { .. }
        | Error::IndexOutOfRange { .. }
        | Error::NonFinite { .. }
        | Error::InvalidInput(_) => InputError::new_err(msg),
    }
}

fn points(a: &PyReadonlyArray2<f64>, what: &str) -> PyResult<Vec<Vec3>> {
    let v = a.as_array();
    if v.ncols() != 3 {
        return Err(InputError::new_err(format!("{what} must have shape (N, 3), got (N, {})", v.ncols())));
    }
    Ok(v.rows().into_iter().map(|r| [r[0], r[1], r[2]]).collect())
}

fn triangles(a: &PyReadonlyArray2<i64>) -> PyResult<Vec<[usize; 3]>> {
    let f = a.as_array();
    if f.ncols() != 3 {
        return Err(InputError::new_err(format!("faces must have shape (T, 3), got (T, {})", f.ncols())));
    }
    f.rows()
        .into_iter()
        .enumerate()
        .map(|(i, r)| {
            if r.iter().any(|&x| x < 0) {
                Err(InputError::new_err(format!("face {i} has a negative vertex index: {:?}", r.to_vec())))
            } else {
                Ok([r[0] as usize, r[1] as usize, r[2] as usize])
            }
        })
        .collect()
}

fn mesh(vertices: &PyReadonlyArray2<f64>, faces: &PyReadonlyArray2<i64>) -> PyResult<TriMesh> {
    TriMesh::new(points(vertices, "vertices")?, triangles(faces)?).map_err(to_py)
}

fn points_out<'py>(py: Python<'py>, v: &[Vec3]) -> Bound<'py, PyArray2<f64>> {
    let flat: Vec<f64> = v.iter().flatten().copied().collect();
    numpy::ndarray::Array2::from_shape_vec((v.len(), 3), flat).expect("N×3").into_pyarray(py)
}

fn triangles_out<'py>(py: Python<'py>, f: &[[usize; 3]]) -> Bound<'py, PyArray2<i64>> {
    let flat: Vec<i64> = f.iter().flatten().map(|&i| i as i64).collect();
    numpy::ndarray::Array2::from_shape_vec((f.len(), 3), flat).expect("T×3").into_pyarray(py)
}

/// Validates a mesh; raises InputError naming the problem.
#[pyfunction]
fn validate_mesh(vertices: PyReadonlyArray2<f64>, faces: PyReadonlyArray2<i64>) -> PyResult<()> {
    mesh(&vertices, &faces).map(|_| ())
}

/// Sorted undirected edges (E, 2), a < b.
#[pyfunction]
fn mesh_edges<'py>(py: Python<'py>, vertices: PyReadonlyArray2<f64>, faces: PyReadonlyArray2<i64>) -> PyResult<Bound<'py, PyArray2<i64>>> {
    let m = mesh(&vertices, &faces)?;
    let flat: Vec<i64> = m.edges().iter().flatten().map(|&i| i as i64).collect();
    Ok(numpy::ndarray::Array2::from_shape_vec((flat.len() / 2, 2), flat).expect("E×2").into_pyarray(py))
}

/// Unit vertex normals (V, 3), weighting "angle" or "area".
#[pyfunction]
#[pyo3(signature = (vertices, faces, weighting="angle"))]
fn vertex_normals<'py>(
    py: Python<'py>,
    vertices: PyReadonlyArray2<f64>,
    faces: PyReadonlyArray2<i64>,
    weighting: &str,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let w = match weighting {
        "angle" => NormalWeighting::Angle,
        "area" => NormalWeighting::Area,
        other => return Err(InputError::new_err(format!("normal weighting must be 'angle' or 'area', got {other:?}"))),
    };
    let m = mesh(&vertices, &faces)?;
    let n = py.allow_threads(|| core_vertex_normals(&m, w));
    Ok(points_out(py, &n))
}

/// Loop subdivision: (vertices (V', 3), faces (4^levels·T, 3)).
#[pyfunction]
fn loop_subdivide<'py>(
    py: Python<'py>,
    vertices: PyReadonlyArray2<f64>,
    faces: PyReadonlyArray2<i64>,
    levels: usize,
) -> PyResult<(Bound<'py, PyArray2<f64>>, Bound<'py, PyArray2<i64>>)> {
    let m = mesh(&vertices, &faces)?;
    let (v, f) = py.allow_threads(|| {
        let s = LoopSubdivision::new(m.faces(), m.n_vertices(), levels)?;
        Ok::<_, Error>((s.apply(m.vertices()), s.fine_faces().to_vec()))
    }).map_err(to_py)?;
    Ok((points_out(py, &v), triangles_out(py, &f)))
}

/// Taubin λ|μ smoothing (the fine-scale layer's smooth bases): vertices (V, 3), `fixed` pinned.
#[pyfunction]
#[pyo3(signature = (vertices, faces, fixed, iterations, lambda_, mu, normal_only))]
#[allow(clippy::too_many_arguments)]
fn taubin_smooth<'py>(
    py: Python<'py>,
    vertices: PyReadonlyArray2<f64>,
    faces: PyReadonlyArray2<i64>,
    fixed: Vec<usize>,
    iterations: usize,
    lambda_: f64,
    mu: f64,
    normal_only: bool,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let m = mesh(&vertices, &faces)?;
    let opts = TaubinOptions { iterations, lambda: lambda_, mu, normal_only };
    let v = py.allow_threads(|| sparsedeform::taubin_smoothing::taubin_smoothing(m.vertices(), m.faces(), &fixed, &opts)).map_err(to_py)?;
    Ok(points_out(py, &v))
}

/// Least-squares `target ≈ s·R·source + t`: returns (R (3, 3), t (3,), s).
#[pyfunction]
#[pyo3(signature = (source, target, indices=None, weights=None, with_scale=false))]
fn rigid_align<'py>(
    py: Python<'py>,
    source: PyReadonlyArray2<f64>,
    target: PyReadonlyArray2<f64>,
    indices: Option<Vec<usize>>,
    weights: Option<PyReadonlyArray1<f64>>,
    with_scale: bool,
) -> PyResult<(Bound<'py, PyArray2<f64>>, Bound<'py, PyArray1<f64>>, f64)> {
    let (s, t) = (points(&source, "source")?, points(&target, "target")?);
    let w = weights.as_ref().map(|w| w.as_array().to_vec());
    let opts = AlignOptions { indices: indices.as_deref(), weights: w.as_deref(), with_scale };
    let x = rigid_alignment(&s, &t, &opts).map_err(to_py)?;
    let r = numpy::ndarray::Array2::from_shape_fn((3, 3), |(i, j)| x.rotation[(i, j)]);
    Ok((r.into_pyarray(py), x.translation.as_slice().to_vec().into_pyarray(py), x.scale))
}

/// RMS vertex distance in units of the reference's largest bounding-box side (Table 2).
#[pyfunction]
fn rms_error(predicted: PyReadonlyArray2<f64>, truth: PyReadonlyArray2<f64>, reference: PyReadonlyArray2<f64>) -> PyResult<f64> {
    sparsedeform::rms_error::rms_error(&points(&predicted, "predicted")?, &points(&truth, "truth")?, &points(&reference, "reference")?)
        .map_err(to_py)
}

/// A mesh prepared for geodesic distance queries (heat method, factorised once).
#[pyclass(frozen, module = "sparsedeform._core")]
struct Geodesic {
    inner: HeatGeodesic,
}

#[pymethods]
impl Geodesic {
    #[new]
    #[pyo3(signature = (vertices, faces, time_factor=1.0))]
    fn new(py: Python<'_>, vertices: PyReadonlyArray2<f64>, faces: PyReadonlyArray2<i64>, time_factor: f64) -> PyResult<Self> {
        let m = mesh(&vertices, &faces)?;
        let inner = py.allow_threads(|| HeatGeodesic::new(&m, HeatOptions { time_factor })).map_err(to_py)?;
        Ok(Self { inner })
    }

    /// Distance from the nearest source vertex to every vertex, (V,).
    fn distance<'py>(&self, py: Python<'py>, sources: Vec<usize>) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let d = py.allow_threads(|| self.inner.distance(&sources)).map_err(to_py)?;
        Ok(d.into_pyarray(py))
    }

    /// `n` farthest-point samples (vertex indices), first the one farthest from `start`.
    #[pyo3(signature = (n, start=None))]
    fn farthest_points<'py>(&self, py: Python<'py>, n: usize, start: Option<usize>) -> PyResult<Bound<'py, PyArray1<i64>>> {
        let idx = py.allow_threads(|| farthest_points(&self.inner, n, start)).map_err(to_py)?;
        Ok(idx.into_iter().map(|i| i as i64).collect::<Vec<_>>().into_pyarray(py))
    }

    #[getter]
    fn n_vertices(&self) -> usize {
        self.inner.mesh().n_vertices()
    }
}

fn frames(a: &PyReadonlyArray3<f64>, what: &str) -> PyResult<Vec<Vec<Vec3>>> {
    let v = a.as_array();
    if v.shape()[2] != 3 {
        return Err(InputError::new_err(format!("{what} must have shape (F, N, 3), got {:?}", v.shape())));
    }
    Ok(v.outer_iter().map(|f| f.rows().into_iter().map(|r| [r[0], r[1], r[2]]).collect()).collect())
}

/// A trained deformation model (the core's `Model`): fit, synthesise, save and load.
#[pyclass(frozen, module = "sparsedeform._core")]
struct Model {
    inner: CoreModel,
}

#[pymethods]
impl Model {
    /// Trains on examples (F, V, 3) aligned to `examples[reference]`; see `sparsedeform.Model.fit`.
    #[staticmethod]
    #[pyo3(signature = (examples, faces, controls, reference, method, n_bones, kc, kp, beta, max_influences, refits, sigma_scale, translation_prior, kcca_regularization, kcca_width))]
    #[allow(clippy::too_many_arguments)]
    fn fit(
        py: Python<'_>,
        examples: PyReadonlyArray3<f64>,
        faces: PyReadonlyArray2<i64>,
        controls: Vec<usize>,
        reference: usize,
        method: &str,
        n_bones: Option<usize>,
        kc: usize,
        kp: usize,
        beta: f64,
        max_influences: usize,
        refits: usize,
        sigma_scale: f64,
        translation_prior: f64,
        kcca_regularization: f64,
        kcca_width: f64,
    ) -> PyResult<Self> {
        let ex = frames(&examples, "examples")?;
        let f = triangles(&faces)?;
        let options = ModelOptions {
            method: Method::parse(method).map_err(to_py)?,
            n_bones,
            kc,
            kp,
            beta,
            max_influences,
            refits,
            sigma_scale,
            translation_prior,
            kcca: KccaOptions { width_scale: kcca_width, regularization: kcca_regularization, components: None },
        };
        let inner = py.allow_threads(|| CoreModel::fit(&ex, &f, &controls, reference, &options)).map_err(to_py)?;
        Ok(Self { inner })
    }

    /// One frame: controls (K, 3) -> vertices (V, 3).
    fn synthesize<'py>(&self, py: Python<'py>, controls: PyReadonlyArray2<f64>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let c = points(&controls, "controls")?;
        let v = py.allow_threads(|| self.inner.synthesize(&c)).map_err(to_py)?;
        Ok(points_out(py, &v))
    }

    /// A batch: controls (F, K, 3) -> vertices (F, V, 3), the GIL released throughout.
    fn synthesize_batch<'py>(&self, py: Python<'py>, controls: PyReadonlyArray3<f64>) -> PyResult<Bound<'py, PyArray3<f64>>> {
        let c = frames(&controls, "controls")?;
        let nv = self.inner.rest().len();
        let out = py.allow_threads(|| c.iter().map(|f| self.inner.synthesize(f)).collect::<Result<Vec<_>, Error>>()).map_err(to_py)?;
        let flat: Vec<f64> = out.iter().flatten().flatten().copied().collect();
        Ok(numpy::ndarray::Array3::from_shape_vec((out.len(), nv, 3), flat).expect("F×V×3").into_pyarray(py))
    }

    /// One frame with per-stage times in seconds: (vertices, {"rotations", "translations", "skinning"}).
    fn synthesize_timed<'py>(&self, py: Python<'py>, controls: PyReadonlyArray2<f64>) -> PyResult<(Bound<'py, PyArray2<f64>>, Bound<'py, PyDict>)> {
        let c = points(&controls, "controls")?;
        let (v, t) = py.allow_threads(|| self.inner.synthesize_timed(&c)).map_err(to_py)?;
        let d = PyDict::new(py);
        d.set_item("rotations", t.rotations)?;
        d.set_item("translations", t.translations)?;
        d.set_item("skinning", t.skinning)?;
        Ok((points_out(py, &v), d))
    }

    /// The model in the versioned binary model format.
    fn to_bytes<'py>(&self, py: Python<'py>) -> Bound<'py, PyBytes> {
        let b = py.allow_threads(|| self.inner.to_bytes());
        PyBytes::new(py, &b)
    }

    /// Reads the model format; raises FormatError on corrupt or unknown data.
    #[staticmethod]
    fn from_bytes(py: Python<'_>, data: &[u8]) -> PyResult<Self> {
        let inner = py.allow_threads(|| CoreModel::from_bytes(data)).map_err(to_py)?;
        Ok(Self { inner })
    }

    #[getter]
    fn method(&self) -> &'static str {
        self.inner.method().name()
    }

    #[getter]
    fn n_bones(&self) -> usize {
        self.inner.n_bones()
    }

    #[getter]
    fn n_examples(&self) -> usize {
        self.inner.n_examples()
    }

    #[getter]
    fn beta(&self) -> f64 {
        self.inner.beta()
    }

    /// {"kc", "kp", "max_influences", "sigma_scale"} as trained.
    #[getter]
    fn options<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let (kc, kp, mi, ss) = self.inner.local_options();
        let d = PyDict::new(py);
        d.set_item("kc", kc)?;
        d.set_item("kp", kp)?;
        d.set_item("max_influences", mi)?;
        d.set_item("sigma_scale", ss)?;
        d.set_item("translation_prior", self.inner.translation_prior())?;
        Ok(d)
    }

    #[getter]
    fn rest<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        points_out(py, self.inner.rest())
    }

    #[getter]
    fn faces<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<i64>> {
        triangles_out(py, self.inner.faces())
    }

    #[getter]
    fn controls<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<i64>> {
        self.inner.controls().iter().map(|&i| i as i64).collect::<Vec<_>>().into_pyarray(py)
    }

    /// Bone of each triangle (T,), or None for the vertex baselines.
    #[getter]
    fn face_bone<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray1<i64>>> {
        self.inner.face_bone().map(|f| f.iter().map(|&b| b as i64).collect::<Vec<_>>().into_pyarray(py))
    }

    /// LBS fitting error of each training example (reference first), or None.
    #[getter]
    fn lbs_errors<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray1<f64>>> {
        self.inner.lbs_errors().map(|e| e.to_vec().into_pyarray(py))
    }

    /// Skinning weights as padded (bones (V, M) int64 with -1 padding, weights (V, M)), or None.
    #[getter]
    fn weights<'py>(&self, py: Python<'py>) -> Option<(Bound<'py, PyArray2<i64>>, Bound<'py, PyArray2<f64>>)> {
        let w = self.inner.weights()?;
        let m = w.influences.iter().map(|i| i.len()).max().unwrap_or(0).max(1);
        let nv = w.influences.len();
        let mut b = numpy::ndarray::Array2::<i64>::from_elem((nv, m), -1);
        let mut v = numpy::ndarray::Array2::<f64>::zeros((nv, m));
        for (i, inf) in w.influences.iter().enumerate() {
            for (k, &(bone, wt)) in inf.iter().enumerate() {
                b[(i, k)] = bone as i64;
                v[(i, k)] = wt;
            }
        }
        Some((b.into_pyarray(py), v.into_pyarray(py)))
    }

    /// Each bone's input control slots (its geometry-local set), or None.
    #[getter]
    fn bone_inputs(&self) -> Option<Vec<Vec<usize>>> {
        self.inner.bone_inputs().map(|b| b.into_iter().map(|s| s.to_vec()).collect())
    }

    // ---- the fine-scale layer (§6.2): training with details and detailed synthesis ----

    /// Trains with a detail layer; see `sparsedeform.Model.fit(details=...)`. `detail_vertices`
    /// and `detail_faces` (one per example) for separate high-res meshes, or neither for the
    /// smooth source (`smooth_iterations`, `smooth_lambda`, `smooth_mu`).
    #[staticmethod]
    #[pyo3(signature = (examples, faces, controls, reference, method, n_bones, kc, kp, beta, max_influences, refits, sigma_scale, translation_prior, kcca_regularization, kcca_width, detail_vertices, detail_faces, levels, smooth_iterations, smooth_lambda, smooth_mu, detail_kcca_regularization, detail_kcca_width, max_ray_distance, shrinkage, smooth_normal_only))]
    #[allow(clippy::too_many_arguments)]
    fn fit_detailed(
        py: Python<'_>,
        examples: PyReadonlyArray3<f64>,
        faces: PyReadonlyArray2<i64>,
        controls: Vec<usize>,
        reference: usize,
        method: &str,
        n_bones: Option<usize>,
        kc: usize,
        kp: usize,
        beta: f64,
        max_influences: usize,
        refits: usize,
        sigma_scale: f64,
        translation_prior: f64,
        kcca_regularization: f64,
        kcca_width: f64,
        detail_vertices: Option<Vec<PyReadonlyArray2<f64>>>,
        detail_faces: Option<Vec<PyReadonlyArray2<i64>>>,
        levels: usize,
        smooth_iterations: usize,
        smooth_lambda: f64,
        smooth_mu: f64,
        detail_kcca_regularization: f64,
        detail_kcca_width: f64,
        max_ray_distance: f64,
        shrinkage: bool,
        smooth_normal_only: bool,
    ) -> PyResult<Self> {
        let ex = frames(&examples, "examples")?;
        let f = triangles(&faces)?;
        let options = ModelOptions {
            method: Method::parse(method).map_err(to_py)?,
            n_bones,
            kc,
            kp,
            beta,
            max_influences,
            refits,
            sigma_scale,
            translation_prior,
            kcca: KccaOptions { width_scale: kcca_width, regularization: kcca_regularization, components: None },
        };
        let meshes: Option<Vec<(Vec<Vec3>, Vec<[usize; 3]>)>> = match (detail_vertices, detail_faces) {
            (Some(v), Some(t)) => {
                if v.len() != t.len() {
                    return Err(InputError::new_err(format!("{} detail vertex arrays but {} face arrays", v.len(), t.len())));
                }
                Some(v.iter().zip(&t).map(|(a, b)| Ok((points(a, "detail vertices")?, triangles(b)?))).collect::<PyResult<Vec<_>>>()?)
            }
            (None, None) => None,
            _ => return Err(InputError::new_err("detail vertices and detail faces go together")),
        };
        let detail_options = DetailOptions {
            levels,
            kcca: KccaOptions { width_scale: detail_kcca_width, regularization: detail_kcca_regularization, components: None },
            max_ray_distance,
            shrinkage,
        };
        let inner = py
            .allow_threads(|| {
                let source = match &meshes {
                    Some(m) => DetailSource::Meshes(m.iter().map(|(v, t)| DetailMesh { vertices: v, faces: t }).collect()),
                    None => DetailSource::Smooth(TaubinOptions { iterations: smooth_iterations, lambda: smooth_lambda, mu: smooth_mu, normal_only: smooth_normal_only }),
                };
                CoreModel::fit_detailed(&ex, &f, &controls, reference, &options, &source, &detail_options)
            })
            .map_err(to_py)?;
        Ok(Self { inner })
    }

    /// One frame: controls (K, 3) -> (base (V, 3), detailed (V', 3)) with detail `mode`.
    fn synthesize_detailed<'py>(&self, py: Python<'py>, controls: PyReadonlyArray2<f64>, mode: &str) -> PyResult<(Bound<'py, PyArray2<f64>>, Bound<'py, PyArray2<f64>>)> {
        let c = points(&controls, "controls")?;
        let mode = DetailMode::parse(mode).map_err(to_py)?;
        let (b, d) = py.allow_threads(|| self.inner.synthesize_detailed(&c, mode)).map_err(to_py)?;
        Ok((points_out(py, &b), points_out(py, &d)))
    }

    /// A batch: controls (F, K, 3) -> detailed vertices (F, V', 3), the GIL released throughout.
    fn synthesize_detailed_batch<'py>(&self, py: Python<'py>, controls: PyReadonlyArray3<f64>, mode: &str) -> PyResult<Bound<'py, PyArray3<f64>>> {
        let c = frames(&controls, "controls")?;
        let mode = DetailMode::parse(mode).map_err(to_py)?;
        let out = py
            .allow_threads(|| c.iter().map(|f| self.inner.synthesize_detailed(f, mode).map(|(_, d)| d)).collect::<Result<Vec<_>, Error>>())
            .map_err(to_py)?;
        let nv = self.inner.details().map_or(0, |d| d.n_detailed());
        let flat: Vec<f64> = out.iter().flatten().flatten().copied().collect();
        Ok(numpy::ndarray::Array3::from_shape_vec((out.len(), nv, 3), flat).expect("F×V'×3").into_pyarray(py))
    }

    /// One detailed frame with per-stage seconds: (base, detailed, {"rotations", "translations",
    /// "skinning", "subdivide", "normals", "displace"}).
    fn synthesize_detailed_timed<'py>(&self, py: Python<'py>, controls: PyReadonlyArray2<f64>, mode: &str) -> PyResult<(Bound<'py, PyArray2<f64>>, Bound<'py, PyArray2<f64>>, Bound<'py, PyDict>)> {
        let c = points(&controls, "controls")?;
        let mode = DetailMode::parse(mode).map_err(to_py)?;
        let (b, d, t) = py.allow_threads(|| self.inner.synthesize_detailed_timed(&c, mode)).map_err(to_py)?;
        let dict = PyDict::new(py);
        dict.set_item("rotations", t.base.rotations)?;
        dict.set_item("translations", t.base.translations)?;
        dict.set_item("skinning", t.base.skinning)?;
        dict.set_item("subdivide", t.detail.subdivide)?;
        dict.set_item("normals", t.detail.normals)?;
        dict.set_item("displace", t.detail.displace)?;
        Ok((points_out(py, &b), points_out(py, &d), dict))
    }

    #[getter]
    fn has_details(&self) -> bool {
        self.inner.has_details()
    }

    /// Triangles of the detailed mesh (T', 3), or None.
    #[getter]
    fn detailed_faces<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray2<i64>>> {
        self.inner.detailed_faces().map(|f| triangles_out(py, f))
    }

    /// The detail layer as a dict (levels, detailed_vertices, bytes_per_vertex, source,
    /// smoothing, direct, rays, fallbacks, cascaded), or None.
    #[getter]
    fn detail_info<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyDict>>> {
        let Some(d) = self.inner.details() else { return Ok(None) };
        let out = PyDict::new(py);
        out.set_item("levels", d.levels())?;
        out.set_item("detailed_vertices", d.n_detailed())?;
        out.set_item("bytes_per_vertex", d.bytes_per_vertex())?;
        out.set_item("source", if d.smoothing().is_some() { "smooth" } else { "meshes" })?;
        match d.smoothing() {
            Some(t) => {
                let s = PyDict::new(py);
                s.set_item("iterations", t.iterations)?;
                s.set_item("lambda", t.lambda)?;
                s.set_item("mu", t.mu)?;
                s.set_item("normal_only", t.normal_only)?;
                out.set_item("smoothing", s)?;
            }
            None => out.set_item("smoothing", py.None())?,
        }
        let st = d.stats();
        out.set_item("direct", st.direct)?;
        out.set_item("rays", st.rays)?;
        out.set_item("fallbacks", st.fallbacks)?;
        out.set_item("cascaded", d.has_cascaded())?;
        out.set_item("shrinkage", vec![d.shrinkage().0, d.shrinkage().1])?;
        Ok(Some(out))
    }
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_function(wrap_pyfunction!(validate_mesh, m)?)?;
    m.add_function(wrap_pyfunction!(mesh_edges, m)?)?;
    m.add_function(wrap_pyfunction!(vertex_normals, m)?)?;
    m.add_function(wrap_pyfunction!(loop_subdivide, m)?)?;
    m.add_function(wrap_pyfunction!(rigid_align, m)?)?;
    m.add_function(wrap_pyfunction!(rms_error, m)?)?;
    m.add_function(wrap_pyfunction!(taubin_smooth, m)?)?;
    m.add_class::<Geodesic>()?;
    m.add_class::<Model>()?;
    m.add("METHODS", Method::ALL.iter().map(|m| m.name()).collect::<Vec<_>>())?;
    m.add("DETAIL_MODES", DetailMode::ALL.iter().map(|m| m.name()).collect::<Vec<_>>())?;
    Ok(())
}
