//! `sparsedeform._core`: thin PyO3 bindings of the core crate.
//!
//! Only conversions live here: numpy arrays in and out, the GIL released around work that
//! takes time, and the core's `Error` mapped one-to-one onto `sparsedeform.errors`. The
//! Python package coerces dtypes and layouts before calling in. Long option lists travel as
//! dicts extracted into structs (`ModelArgs`, `DetailArgs`, `RegisterArgs`) whose keys are the
//! field names. Tuples of arrays are the Python return values, hence the allowance below.
#![allow(clippy::type_complexity)]

use numpy::{IntoPyArray, PyArray1, PyArrayMethods, PyArray2, PyArray3, PyReadonlyArray1, PyReadonlyArray2, PyReadonlyArray3};
use pyo3::types::{PyBytes, PyDict};
use pyo3::prelude::*;
use sparsedeform::farthest_point::farthest_points;
use sparsedeform::local_controls::nearest_edge_path_distance;
use sparsedeform::geodesic::{HeatGeodesic, HeatOptions};
use sparsedeform::loop_subdivision::LoopSubdivision;
use sparsedeform::normals::{vertex_normals as core_vertex_normals, NormalWeighting};
use sparsedeform::rigid_alignment::{rigid_alignment, AlignOptions};
use sparsedeform::kcca::KccaOptions;
use sparsedeform::model::{Method, Model as CoreModel, ModelOptions};
use sparsedeform::ik::{IkMethod, IkOptions, Joint, Skeleton as CoreSkeleton};
use sparsedeform::pose_prior::Features;
use sparsedeform::{Error, TriMesh, Vec3};
use sparsedeform::closest_point::MeshDefects;
use sparsedeform::laplacian_smoothing::laplacian_smoothing as core_laplacian_smoothing;
use sparsedeform::registration::{register_scan as core_register_scan, RegisterOptions};
use sparsedeform::template_fitting::{FitOptions, Marker};
use sparsedeform::detail_layer::{DetailMesh, DetailMode, DetailOptions, DetailSource};
use sparsedeform::taubin_smoothing::TaubinOptions;
use sparsedeform::skeleton_format::SkeletonFile;
use sparsedeform::track_format::Track;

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

/// A new (n, 3) float64 array for the core to fill: no copy of a result. Zeroed, not
/// uninitialised, so that no Rust reference ever points at uninitialised memory. The zeroing
/// is not free where the allocator reuses memory (calloc then clears it: about 0.2 ms for
/// a 200K-vertex detailed frame's two arrays); `Model.synthesize(..., out=)` avoids it.
fn points_array(py: Python<'_>, n: usize) -> Bound<'_, PyArray2<f64>> {
    PyArray2::<f64>::zeros(py, [n, 3], false)
}

/// A new (f, n, 3) float64 array for the core to fill frame by frame (zeroed, as
/// `points_array`).
fn frames_array(py: Python<'_>, f: usize, n: usize) -> Bound<'_, PyArray3<f64>> {
    PyArray3::<f64>::zeros(py, [f, n, 3], false)
}

/// `flat` (a multiple of 3 long) as points.
fn as_rows(flat: &mut [f64]) -> &mut [Vec3] {
    // SAFETY: `[f64; 3]` has the size of three f64 and their alignment; the length is the rows'.
    unsafe { std::slice::from_raw_parts_mut(flat.as_mut_ptr() as *mut Vec3, flat.len() / 3) }
}

/// The rows of a C-contiguous (f, n, 3) float64 array (made by `frames_array`), f · n of them.
fn frame_rows_mut<'a>(a: &'a mut numpy::PyReadwriteArray3<'_, f64>) -> &'a mut [Vec3] {
    as_rows(a.as_slice_mut().expect("a fresh array is contiguous"))
}

/// The rows of a C-contiguous (n, 3) float64 array (made by `points_array`).
fn rows_mut<'a>(a: &'a mut numpy::PyReadwriteArray2<'_, f64>) -> &'a mut [Vec3] {
    as_rows(a.as_slice_mut().expect("a fresh array is contiguous"))
}

/// The rows of a caller's output array `out` (`n` × 3 float64, C-contiguous, writeable),
/// or an error naming what is wrong with it.
fn out_rows<'a>(out: &'a mut numpy::PyReadwriteArray2<'_, f64>, n: usize, what: &str) -> PyResult<&'a mut [Vec3]> {
    let shape = out.as_array().shape().to_vec();
    if shape != [n, 3] {
        return Err(InputError::new_err(format!("out must have the {what} shape ({n}, 3), got {shape:?}")));
    }
    out.as_slice_mut().map(as_rows).map_err(|_| InputError::new_err("out must be C-contiguous"))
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

/// A mesh prepared for geodesic distance queries: edge paths, and the heat method factorised
/// on its first use (so that meshes it cannot handle still get edge paths).
#[pyclass(frozen, module = "sparsedeform._core")]
struct Geodesic {
    mesh: TriMesh,
    time_factor: f64,
    heat: std::sync::OnceLock<HeatGeodesic>,
}

#[pymethods]
impl Geodesic {
    #[new]
    #[pyo3(signature = (vertices, faces, time_factor=1.0))]
    fn new(vertices: PyReadonlyArray2<f64>, faces: PyReadonlyArray2<i64>, time_factor: f64) -> PyResult<Self> {
        if !(time_factor > 0.0 && time_factor.is_finite()) {
            return Err(InputError::new_err(format!("heat time factor must be positive, got {time_factor}")));
        }
        Ok(Self { mesh: mesh(&vertices, &faces)?, time_factor, heat: std::sync::OnceLock::new() })
    }

    /// Heat-method distance from the nearest source vertex to every vertex, (V,).
    fn distance<'py>(&self, py: Python<'py>, sources: Vec<usize>) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let d = py
            .allow_threads(|| {
                let heat = match self.heat.get() {
                    Some(h) => h,
                    None => {
                        let h = HeatGeodesic::new(&self.mesh, HeatOptions { time_factor: self.time_factor })?;
                        self.heat.get_or_init(|| h)
                    }
                };
                heat.distance(&sources)
            })
            .map_err(to_py)?;
        Ok(d.into_pyarray(py))
    }

    /// Shortest-path distance along the mesh edges from the nearest source vertex to every
    /// vertex, (V,) (`+inf` where unreachable): an upper bound of the geodesic distance that,
    /// unlike the heat method, holds far from the sources on very uneven meshes.
    fn edge_distance<'py>(&self, py: Python<'py>, sources: Vec<usize>) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let d = py.allow_threads(|| nearest_edge_path_distance(&self.mesh, &sources)).map_err(to_py)?;
        Ok(d.into_pyarray(py))
    }

    /// `n` farthest-point samples (vertex indices), first the one farthest from `start`.
    #[pyo3(signature = (n, start=None))]
    fn farthest_points<'py>(&self, py: Python<'py>, n: usize, start: Option<usize>) -> PyResult<Bound<'py, PyArray1<i64>>> {
        let idx = py.allow_threads(|| farthest_points(&self.mesh, n, start)).map_err(to_py)?;
        Ok(idx.into_iter().map(|i| i as i64).collect::<Vec<_>>().into_pyarray(py))
    }

    #[getter]
    fn n_vertices(&self) -> usize {
        self.mesh.n_vertices()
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
    /// The base buffer of `synthesize_detailed_out`, kept between frames (an animation
    /// loop's frames then allocate nothing); a concurrent call makes its own.
    base: std::sync::Mutex<Vec<Vec3>>,
}

impl Model {
    /// Zeroed (V, 3) and (V', 3) arrays for one detailed frame (V' = 0 without a
    /// detail layer; the core then refuses the synthesis).
    fn detailed_arrays<'py>(&self, py: Python<'py>) -> PyResult<(Bound<'py, PyArray2<f64>>, Bound<'py, PyArray2<f64>>)> {
        let nf = self.inner.details().map_or(0, |d| d.n_detailed());
        Ok((points_array(py, self.inner.rest().len()), points_array(py, nf)))
    }
}

#[pymethods]
impl Model {
    /// Trains on examples (F, V, 3) aligned to `examples[reference]`; `options` is a dict of
    /// the large-scale options (see [`ModelArgs`] and `sparsedeform.Model.fit`).
    #[staticmethod]
    fn fit(py: Python<'_>, examples: PyReadonlyArray3<f64>, faces: PyReadonlyArray2<i64>, controls: Vec<usize>, reference: usize, options: ModelArgs) -> PyResult<Self> {
        let ex = frames(&examples, "examples")?;
        let f = triangles(&faces)?;
        let options = options.to_core()?;
        let inner = py.allow_threads(|| CoreModel::fit(&ex, &f, &controls, reference, &options)).map_err(to_py)?;
        Ok(Self { inner, base: Default::default() })
    }

    /// One frame: controls (K, 3) -> vertices (V, 3).
    fn synthesize<'py>(&self, py: Python<'py>, controls: PyReadonlyArray2<f64>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let c = points(&controls, "controls")?;
        let v = points_array(py, self.inner.rest().len());
        let mut w = v.readwrite();
        let out = rows_mut(&mut w);
        py.allow_threads(|| self.inner.synthesize_into(&c, out)).map_err(to_py)?;
        drop(w);
        Ok(v)
    }

    /// One frame into the caller's (V, 3) float64 array `out` (C-contiguous): nothing is
    /// allocated, so an animation loop can reuse one array.
    fn synthesize_out(&self, py: Python<'_>, controls: PyReadonlyArray2<f64>, out: &Bound<'_, PyArray2<f64>>) -> PyResult<()> {
        let c = points(&controls, "controls")?;
        let mut w = out.try_readwrite().map_err(|e| InputError::new_err(format!("out: {e}")))?;
        let rows = out_rows(&mut w, self.inner.rest().len(), "vertex")?;
        py.allow_threads(|| self.inner.synthesize_into(&c, rows)).map_err(to_py)?;
        Ok(())
    }

    /// One detailed frame into the caller's (V', 3) float64 array `out` (C-contiguous); the
    /// base mesh goes to a buffer the model keeps.
    fn synthesize_detailed_out(&self, py: Python<'_>, controls: PyReadonlyArray2<f64>, mode: &str, out: &Bound<'_, PyArray2<f64>>) -> PyResult<()> {
        let c = points(&controls, "controls")?;
        let mode = DetailMode::parse(mode).map_err(to_py)?;
        let nf = self.inner.details().map_or(0, |d| d.n_detailed());
        let mut w = out.try_readwrite().map_err(|e| InputError::new_err(format!("out: {e}")))?;
        let rows = out_rows(&mut w, nf, "detailed vertex")?;
        let nv = self.inner.rest().len();
        py.allow_threads(|| {
            let mut own = Vec::new();
            let mut guard = self.base.try_lock().ok();
            let base = guard.as_deref_mut().unwrap_or(&mut own);
            base.resize(nv, [0.0; 3]);
            self.inner.synthesize_detailed_into(&c, mode, base, rows).map(drop)
        })
        .map_err(to_py)
    }

    /// A batch: controls (F, K, 3) -> vertices (F, V, 3), the GIL released throughout; each
    /// frame is written straight into the result (no per-frame copy, no second batch).
    fn synthesize_batch<'py>(&self, py: Python<'py>, controls: PyReadonlyArray3<f64>) -> PyResult<Bound<'py, PyArray3<f64>>> {
        let c = frames(&controls, "controls")?;
        let nv = self.inner.rest().len();
        let out = frames_array(py, c.len(), nv);
        let mut w = out.readwrite();
        let rows = frame_rows_mut(&mut w);
        py.allow_threads(|| c.iter().zip(rows.chunks_mut(nv.max(1))).try_for_each(|(f, o)| self.inner.synthesize_into(f, o).map(drop))).map_err(to_py)?;
        drop(w);
        Ok(out)
    }

    /// One frame with per-stage times in seconds: (vertices, {"rotations", "translations", "skinning"}).
    fn synthesize_timed<'py>(&self, py: Python<'py>, controls: PyReadonlyArray2<f64>) -> PyResult<(Bound<'py, PyArray2<f64>>, Bound<'py, PyDict>)> {
        let c = points(&controls, "controls")?;
        let v = points_array(py, self.inner.rest().len());
        let mut w = v.readwrite();
        let out = rows_mut(&mut w);
        let t = py.allow_threads(|| self.inner.synthesize_into(&c, out)).map_err(to_py)?;
        drop(w);
        let d = PyDict::new(py);
        d.set_item("rotations", t.rotations)?;
        d.set_item("translations", t.translations)?;
        d.set_item("skinning", t.skinning)?;
        Ok((v, d))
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
        Ok(Self { inner, base: Default::default() })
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

    /// The training examples' control positions (F, K, 3), reference first; None when some
    /// control is the input of no bone.
    #[getter]
    fn example_controls<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray3<f64>>> {
        let ex = self.inner.example_controls()?;
        let k = self.inner.controls().len();
        let flat: Vec<f64> = ex.iter().flatten().flatten().copied().collect();
        Some(numpy::ndarray::Array3::from_shape_vec((ex.len(), k, 3), flat).expect("F×K×3").into_pyarray(py))
    }

    /// A copy whose Poisson translation solve uses another control weight β.
    fn with_beta(&self, py: Python<'_>, beta: f64) -> PyResult<Self> {
        let inner = py.allow_threads(|| self.inner.with_beta(beta)).map_err(to_py)?;
        Ok(Self { inner, base: Default::default() })
    }

    // ---- the fine-scale layer (§6.2): training with details and detailed synthesis ----

    /// Trains with a detail layer; see `sparsedeform.Model.fit(details=...)`. `options` as in
    /// `fit`, `details` a dict of the fine-scale options ([`DetailArgs`]); `detail_vertices` and
    /// `detail_faces` (one per example) for separate high-res meshes, or neither for the
    /// smooth source (`details["smooth_*"]`).
    #[staticmethod]
    #[pyo3(signature = (examples, faces, controls, reference, options, details, detail_vertices=None, detail_faces=None))]
    #[allow(clippy::too_many_arguments)]
    fn fit_detailed(
        py: Python<'_>,
        examples: PyReadonlyArray3<f64>,
        faces: PyReadonlyArray2<i64>,
        controls: Vec<usize>,
        reference: usize,
        options: ModelArgs,
        details: DetailArgs,
        detail_vertices: Option<Vec<PyReadonlyArray2<f64>>>,
        detail_faces: Option<Vec<PyReadonlyArray2<i64>>>,
    ) -> PyResult<Self> {
        let ex = frames(&examples, "examples")?;
        let f = triangles(&faces)?;
        let options = options.to_core()?;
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
            levels: details.levels,
            kcca: KccaOptions { width_scale: details.detail_kcca_width, regularization: details.detail_kcca_regularization, components: None },
            max_ray_distance: details.max_ray_distance,
            shrinkage: details.shrinkage,
        };
        let smooth = TaubinOptions { iterations: details.smooth_iterations, lambda: details.smooth_lambda, mu: details.smooth_mu, normal_only: details.smooth_normal_only };
        let inner = py
            .allow_threads(|| {
                let source = match &meshes {
                    Some(m) => DetailSource::Meshes(m.iter().map(|(v, t)| DetailMesh { vertices: v, faces: t }).collect()),
                    None => DetailSource::Smooth(smooth),
                };
                CoreModel::fit_detailed(&ex, &f, &controls, reference, &options, &source, &detail_options)
            })
            .map_err(to_py)?;
        Ok(Self { inner, base: Default::default() })
    }

    /// One frame: controls (K, 3) -> (base (V, 3), detailed (V', 3)) with detail `mode`.
    fn synthesize_detailed<'py>(&self, py: Python<'py>, controls: PyReadonlyArray2<f64>, mode: &str) -> PyResult<(Bound<'py, PyArray2<f64>>, Bound<'py, PyArray2<f64>>)> {
        let c = points(&controls, "controls")?;
        let mode = DetailMode::parse(mode).map_err(to_py)?;
        let (b, d) = self.detailed_arrays(py)?;
        let (mut bw, mut dw) = (b.readwrite(), d.readwrite());
        let (bo, dout) = (rows_mut(&mut bw), rows_mut(&mut dw));
        py.allow_threads(|| self.inner.synthesize_detailed_into(&c, mode, bo, dout)).map_err(to_py)?;
        drop((bw, dw));
        Ok((b, d))
    }

    /// A batch: controls (F, K, 3) -> detailed vertices (F, V', 3), the GIL released throughout;
    /// each frame is written straight into the result (one base buffer reused).
    fn synthesize_detailed_batch<'py>(&self, py: Python<'py>, controls: PyReadonlyArray3<f64>, mode: &str) -> PyResult<Bound<'py, PyArray3<f64>>> {
        let c = frames(&controls, "controls")?;
        let mode = DetailMode::parse(mode).map_err(to_py)?;
        let nf = self.inner.details().map_or(0, |d| d.n_detailed());
        let out = frames_array(py, c.len(), nf);
        let mut w = out.readwrite();
        let rows = frame_rows_mut(&mut w);
        py.allow_threads(|| {
            let mut base = vec![[0.0; 3]; self.inner.rest().len()];
            if nf == 0 {
                // No detail layer: the core's error for the first frame (an empty batch is empty).
                return c.first().map_or(Ok(()), |f| self.inner.synthesize_detailed_into(f, mode, &mut base, &mut []).map(drop));
            }
            c.iter().zip(rows.chunks_mut(nf)).try_for_each(|(f, o)| self.inner.synthesize_detailed_into(f, mode, &mut base, o).map(drop))
        })
        .map_err(to_py)?;
        drop(w);
        Ok(out)
    }

    /// One detailed frame with per-stage seconds: (base, detailed, {"rotations", "translations",
    /// "skinning", "subdivide", "normals_displace"}).
    fn synthesize_detailed_timed<'py>(&self, py: Python<'py>, controls: PyReadonlyArray2<f64>, mode: &str) -> PyResult<(Bound<'py, PyArray2<f64>>, Bound<'py, PyArray2<f64>>, Bound<'py, PyDict>)> {
        let c = points(&controls, "controls")?;
        let mode = DetailMode::parse(mode).map_err(to_py)?;
        let (b, d) = self.detailed_arrays(py)?;
        let (mut bw, mut dw) = (b.readwrite(), d.readwrite());
        let (bo, dout) = (rows_mut(&mut bw), rows_mut(&mut dw));
        let t = py.allow_threads(|| self.inner.synthesize_detailed_into(&c, mode, bo, dout)).map_err(to_py)?;
        drop((bw, dw));
        let dict = PyDict::new(py);
        dict.set_item("rotations", t.base.rotations)?;
        dict.set_item("translations", t.base.translations)?;
        dict.set_item("skinning", t.base.skinning)?;
        dict.set_item("subdivide", t.detail.subdivide)?;
        dict.set_item("normals_displace", t.detail.normals_and_displace)?;
        Ok((b, d, dict))
    }

    /// Rig frames of a batch: controls (F, K, 3) -> (rotations (F, B, 3, 3), translations
    /// (F, B, 3), detail weights (F, #examples) or None), each bone's `pose_from_rest`; with
    /// `mode` (a detail mode name) that mode's blend-shape weights. The GIL released throughout.
    #[pyo3(signature = (controls, mode=None))]
    fn rig_frames<'py>(
        &self,
        py: Python<'py>,
        controls: PyReadonlyArray3<f64>,
        mode: Option<&str>,
    ) -> PyResult<(Bound<'py, numpy::PyArray4<f64>>, Bound<'py, PyArray3<f64>>, Option<Bound<'py, PyArray2<f64>>>)> {
        let c = frames(&controls, "controls")?;
        let mode = mode.map(DetailMode::parse).transpose().map_err(to_py)?;
        let out = py.allow_threads(|| c.iter().map(|f| self.inner.rig_frame(f, mode)).collect::<Result<Vec<_>, Error>>()).map_err(to_py)?;
        let (nf, nb) = (out.len(), self.inner.n_bones());
        let mut r = numpy::ndarray::Array4::<f64>::zeros((nf, nb, 3, 3));
        let mut t = numpy::ndarray::Array3::<f64>::zeros((nf, nb, 3));
        for (f, frame) in out.iter().enumerate() {
            for (b, x) in frame.pose_from_rest.iter().enumerate() {
                for i in 0..3 {
                    t[(f, b, i)] = x.translation[i];
                    for j in 0..3 {
                        r[(f, b, i, j)] = x.rotation[(i, j)];
                    }
                }
            }
        }
        let w = match out.first().and_then(|f| f.detail.as_ref()) {
            None => None,
            Some(d0) => {
                let n = d0.weights.len();
                let flat: Vec<f64> = out.iter().flat_map(|f| f.detail.as_ref().expect("every frame has weights").weights.iter().copied()).collect();
                Some(numpy::ndarray::Array2::from_shape_vec((nf, n), flat).expect("F×n").into_pyarray(py))
            }
        };
        Ok((r.into_pyarray(py), t.into_pyarray(py), w))
    }

    /// The detailed mesh as an engine rig for detail `mode`: a dict of rest (V', 3), normals
    /// (V', 3), faces (T', 3), bones (V', M) int64 with -1 padding, weights (V', M),
    /// max_cut_weight and targets (#examples, V', 3); weights cut to `max_influences` (None:
    /// the model's limit).
    #[pyo3(signature = (mode, max_influences=None))]
    fn blend_shape_rig<'py>(&self, py: Python<'py>, mode: &str, max_influences: Option<usize>) -> PyResult<Bound<'py, PyDict>> {
        let mode = DetailMode::parse(mode).map_err(to_py)?;
        let rig = py.allow_threads(|| self.inner.blend_shape_rig(mode, max_influences)).map_err(to_py)?;
        let nv = rig.rest.len();
        let m = rig.weights.influences.iter().map(|i| i.len()).max().unwrap_or(0).max(1);
        let mut b = numpy::ndarray::Array2::<i64>::from_elem((nv, m), -1);
        let mut v = numpy::ndarray::Array2::<f64>::zeros((nv, m));
        for (i, inf) in rig.weights.influences.iter().enumerate() {
            for (k, &(bone, wt)) in inf.iter().enumerate() {
                b[(i, k)] = bone as i64;
                v[(i, k)] = wt;
            }
        }
        let flat: Vec<f64> = rig.targets.iter().flatten().flatten().copied().collect();
        let targets = numpy::ndarray::Array3::from_shape_vec((rig.targets.len(), nv, 3), flat).expect("n×V'×3");
        let d = PyDict::new(py);
        d.set_item("mode", mode.name())?;
        d.set_item("rest", points_out(py, &rig.rest))?;
        d.set_item("normals", points_out(py, &rig.normals))?;
        d.set_item("faces", triangles_out(py, &rig.faces))?;
        d.set_item("bones", b.into_pyarray(py))?;
        d.set_item("weights", v.into_pyarray(py))?;
        d.set_item("max_cut_weight", rig.max_cut_weight)?;
        d.set_item("targets", targets.into_pyarray(py))?;
        Ok(d)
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
        out.set_item("operator_bytes", d.operator_bytes())?;
        out.set_item("frame_bytes", d.frame_bytes())?;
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

/// A skeleton over the control points with damped-least-squares IK (the core's `ik::Skeleton`).
#[pyclass(frozen, module = "sparsedeform._core")]
struct Skeleton {
    inner: CoreSkeleton,
}

fn ik_options(damping: f64, max_iterations: usize, tolerance: f64, method: &str) -> PyResult<IkOptions> {
    let method = match method {
        "dls" => IkMethod::Dls,
        "prior_start" => IkMethod::PriorStart,
        "prior" => IkMethod::Prior,
        other => return Err(InputError::new_err(format!("unknown IK method {other:?} (prior, prior_start, dls)"))),
    };
    Ok(IkOptions { damping, max_iterations, tolerance, method })
}

#[pymethods]
impl Skeleton {
    /// Joints given as parallel lists (names, controls, parents; None for a root); examples
    /// (P, K, 3): the training poses' controls, for the pose prior.
    #[new]
    #[pyo3(signature = (names, controls, parents, end_effectors, rest, examples=None))]
    fn new(
        py: Python<'_>,
        names: Vec<String>,
        controls: Vec<usize>,
        parents: Vec<Option<usize>>,
        end_effectors: Vec<usize>,
        rest: PyReadonlyArray2<f64>,
        examples: Option<PyReadonlyArray3<f64>>,
    ) -> PyResult<Self> {
        if names.len() != controls.len() || names.len() != parents.len() {
            return Err(InputError::new_err(format!(
                "joint lists differ in length: {} names, {} controls, {} parents",
                names.len(),
                controls.len(),
                parents.len()
            )));
        }
        let joints = names.into_iter().zip(controls).zip(parents).map(|((name, control), parent)| Joint { name, control, parent }).collect();
        let mut inner = CoreSkeleton::new(joints, end_effectors, &points(&rest, "rest controls")?).map_err(to_py)?;
        if let Some(ex) = examples {
            let ex = frames(&ex, "example controls")?;
            inner = py.allow_threads(move || inner.with_examples(&ex)).map_err(to_py)?;
        }
        Ok(Self { inner })
    }

    #[getter]
    fn has_prior(&self) -> bool {
        self.inner.prior().is_some()
    }

    /// Per internal control of the pose prior: (control, "affine" or "quadratic", ridge λ, RBF width scale or 0).
    #[getter]
    fn prior_choices(&self) -> Vec<(usize, &'static str, f64, f64)> {
        let name = |f: Features| if f == Features::Affine { "affine" } else { "quadratic" };
        self.inner.prior().map(|p| p.choices().into_iter().map(|(c, f, l, w)| (c, name(f), l, w)).collect()).unwrap_or_default()
    }

    #[getter]
    fn n_controls(&self) -> usize {
        self.inner.n_controls()
    }

    #[getter]
    fn end_effectors(&self) -> Vec<usize> {
        self.inner.end_effectors().to_vec()
    }

    #[getter]
    fn internal_controls(&self) -> Vec<usize> {
        self.inner.internal_controls()
    }

    #[getter]
    fn scale(&self) -> f64 {
        self.inner.scale()
    }

    #[getter]
    fn rest<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        points_out(py, self.inner.rest())
    }

    /// One pose: (controls (K, 3), iterations, max_error).
    fn solve<'py>(
        &self,
        py: Python<'py>,
        start: PyReadonlyArray2<f64>,
        targets: PyReadonlyArray2<f64>,
        damping: f64,
        max_iterations: usize,
        tolerance: f64,
        method: &str,
    ) -> PyResult<(Bound<'py, PyArray2<f64>>, usize, f64)> {
        let (s, t) = (points(&start, "start")?, points(&targets, "targets")?);
        let o = ik_options(damping, max_iterations, tolerance, method)?;
        let sol = py.allow_threads(|| self.inner.solve(&s, &t, &o)).map_err(to_py)?;
        Ok((points_out(py, &sol.controls), sol.iterations, sol.max_error))
    }

    /// Frames (F, E, 3), each from the previous solution: (controls (F, K, 3), iterations (F,), max_error (F,)).
    #[allow(clippy::type_complexity)]
    fn solve_sequence<'py>(
        &self,
        py: Python<'py>,
        start: PyReadonlyArray2<f64>,
        targets: PyReadonlyArray3<f64>,
        damping: f64,
        max_iterations: usize,
        tolerance: f64,
        method: &str,
    ) -> PyResult<(Bound<'py, PyArray3<f64>>, Bound<'py, PyArray1<i64>>, Bound<'py, PyArray1<f64>>)> {
        let (s, t) = (points(&start, "start")?, frames(&targets, "targets")?);
        let o = ik_options(damping, max_iterations, tolerance, method)?;
        let sols = py.allow_threads(|| self.inner.solve_sequence(&s, &t, &o)).map_err(to_py)?;
        let k = self.inner.n_controls();
        let flat: Vec<f64> = sols.iter().flat_map(|x| x.controls.iter().flatten().copied()).collect();
        let controls = numpy::ndarray::Array3::from_shape_vec((sols.len(), k, 3), flat).expect("F×K×3").into_pyarray(py);
        let iterations: Vec<i64> = sols.iter().map(|x| x.iterations as i64).collect();
        let errors: Vec<f64> = sols.iter().map(|x| x.max_error).collect();
        Ok((controls, iterations.into_pyarray(py), errors.into_pyarray(py)))
    }
}

/// Mesh defects: {"non_manifold_edges": (N, 2) int64, "degenerate_faces": (D,) int64, "boundary_edges": int}.
#[pyfunction]
fn mesh_defects<'py>(py: Python<'py>, vertices: PyReadonlyArray2<f64>, faces: PyReadonlyArray2<i64>) -> PyResult<Bound<'py, PyDict>> {
    let m = mesh(&vertices, &faces)?;
    let d = py.allow_threads(|| MeshDefects::of(&m));
    let flat: Vec<i64> = d.non_manifold_edges.iter().flatten().map(|&i| i as i64).collect();
    let out = PyDict::new(py);
    out.set_item("non_manifold_edges", numpy::ndarray::Array2::from_shape_vec((flat.len() / 2, 2), flat).expect("N×2").into_pyarray(py))?;
    out.set_item("degenerate_faces", d.degenerate_faces.iter().map(|&f| f as i64).collect::<Vec<_>>().into_pyarray(py))?;
    out.set_item("boundary_edges", d.boundary_edges)?;
    Ok(out)
}

/// Distance of every point (N, 3) to the surface of a mesh (any topology, holes allowed): (N,).
#[pyfunction]
fn surface_distances<'py>(py: Python<'py>, vertices: PyReadonlyArray2<f64>, faces: PyReadonlyArray2<i64>, points: PyReadonlyArray2<f64>) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let m = mesh(&vertices, &faces)?;
    let q = self::points(&points, "points")?;
    let d = py.allow_threads(|| sparsedeform::closest_point::ScanSurface::new(&m).and_then(|s| s.distances(&q))).map_err(to_py)?;
    Ok(d.into_pyarray(py))
}

/// Implicit cotangent-Laplacian smoothing: `steps` steps of `strength` (in squared mean edge lengths).
#[pyfunction]
fn laplacian_smoothing<'py>(py: Python<'py>, vertices: PyReadonlyArray2<f64>, faces: PyReadonlyArray2<i64>, strength: f64, steps: usize) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let m = mesh(&vertices, &faces)?;
    let v = py.allow_threads(|| core_laplacian_smoothing(&m, strength, steps)).map_err(to_py)?;
    Ok(points_out(py, &v))
}

/// Registers one scan to the template from markers (template vertex, point on the scan);
/// returns a dict: rotation, translation, scale (template_from_scan), aligned_scan, vertices,
/// distances, matched, rms_distance, marker_rms, iterations, rejected_markers, graph_used. `options` is a
/// dict ([`RegisterArgs`]).
#[pyfunction]
#[allow(clippy::too_many_arguments)]
fn register_scan<'py>(
    py: Python<'py>,
    template_vertices: PyReadonlyArray2<f64>,
    template_faces: PyReadonlyArray2<i64>,
    scan_vertices: PyReadonlyArray2<f64>,
    scan_faces: PyReadonlyArray2<i64>,
    marker_vertices: Vec<usize>,
    marker_points: PyReadonlyArray2<f64>,
    options: RegisterArgs,
) -> PyResult<Bound<'py, PyDict>> {
    let template = mesh(&template_vertices, &template_faces)?;
    let scan = mesh(&scan_vertices, &scan_faces)?;
    let pts = points(&marker_points, "marker points")?;
    if pts.len() != marker_vertices.len() {
        return Err(InputError::new_err(format!("{} marker vertices but {} marker points", marker_vertices.len(), pts.len())));
    }
    let markers: Vec<Marker> = marker_vertices.iter().zip(&pts).map(|(&vertex, &point)| Marker { vertex, point }).collect();
    let o = options;
    let fit = FitOptions {
        stiffness: o.stiffness,
        marker_weight: o.marker_weight,
        marker_rings: o.marker_rings,
        marker_iterations: o.marker_iterations,
        graph_nodes: o.graph_nodes,
        graph_data: o.graph_data,
        iterations: o.iterations,
        tolerance: o.tolerance,
        max_normal_angle: o.max_normal_angle,
        distance_rejection: o.distance_rejection,
        reject_boundary: o.reject_boundary,
        point_to_plane: o.point_to_plane,
        marker_outlier: o.marker_outlier,
        start_shape: o.start_shape,
        intrinsic_weights: o.intrinsic_weights,
        limb_search: o.limb_search,
    };
    let options = RegisterOptions { with_scale: o.with_scale, marker_stretch: o.marker_stretch, wrong_marker_factor: o.wrong_marker_factor, fit };
    let r = py.allow_threads(|| core_register_scan(&template, &scan, &markers, &options)).map_err(to_py)?;
    let d = PyDict::new(py);
    let x = &r.template_from_scan;
    d.set_item("rotation", numpy::ndarray::Array2::from_shape_fn((3, 3), |(i, j)| x.rotation[(i, j)]).into_pyarray(py))?;
    d.set_item("translation", x.translation.as_slice().to_vec().into_pyarray(py))?;
    d.set_item("scale", x.scale)?;
    d.set_item("aligned_scan", points_out(py, &r.aligned_scan))?;
    d.set_item("vertices", points_out(py, &r.fit.vertices))?;
    d.set_item("distances", r.fit.distances.clone().into_pyarray(py))?;
    d.set_item("matched", numpy::PyArray1::from_vec(py, r.fit.matched.clone()))?;
    d.set_item("rms_distance", r.fit.rms_distance)?;
    d.set_item("marker_rms", r.fit.marker_rms)?;
    d.set_item("iterations", r.fit.iterations)?;
    d.set_item("rejected_markers", r.fit.rejected_markers.clone())?;
    d.set_item("graph_used", r.fit.graph_used)?;
    d.set_item("limbs_turned", r.fit.limbs_turned)?;
    d.set_item("limbs_tried", r.fit.limbs_tried)?;
    Ok(d)
}

/// The core's default fitting options, so that Python states them once.
#[pyfunction]
fn fit_defaults(py: Python<'_>) -> PyResult<Bound<'_, PyDict>> {
    let o = FitOptions::default();
    let d = PyDict::new(py);
    d.set_item("stiffness", o.stiffness)?;
    d.set_item("marker_weight", o.marker_weight)?;
    d.set_item("marker_rings", o.marker_rings)?;
    d.set_item("marker_iterations", o.marker_iterations)?;
    d.set_item("graph_nodes", o.graph_nodes)?;
    d.set_item("graph_data", o.graph_data)?;
    d.set_item("iterations", o.iterations)?;
    d.set_item("tolerance", o.tolerance)?;
    d.set_item("max_normal_angle", o.max_normal_angle)?;
    d.set_item("distance_rejection", o.distance_rejection)?;
    d.set_item("reject_boundary", o.reject_boundary)?;
    d.set_item("point_to_plane", o.point_to_plane)?;
    d.set_item("marker_outlier", o.marker_outlier)?;
    d.set_item("start_shape", o.start_shape)?;
    d.set_item("intrinsic_weights", o.intrinsic_weights)?;
    d.set_item("limb_search", o.limb_search)?;
    d.set_item("marker_stretch", RegisterOptions::default().marker_stretch)?;
    d.set_item("wrong_marker_factor", RegisterOptions::default().wrong_marker_factor)?;
    Ok(d)
}

/// The options of `register_scan`: the keys of `fit_defaults` and `with_scale`, a dict like
/// [`ModelArgs`].
#[derive(FromPyObject)]
#[pyo3(from_item_all)]
struct RegisterArgs {
    with_scale: bool,
    stiffness: Vec<f64>,
    marker_weight: f64,
    marker_rings: usize,
    marker_iterations: usize,
    graph_nodes: usize,
    graph_data: Vec<f64>,
    iterations: usize,
    tolerance: f64,
    max_normal_angle: f64,
    distance_rejection: f64,
    reject_boundary: bool,
    point_to_plane: f64,
    marker_outlier: f64,
    start_shape: bool,
    intrinsic_weights: bool,
    limb_search: f64,
    marker_stretch: f64,
    wrong_marker_factor: f64,
}

/// The large-scale training options, extracted from the dict `sparsedeform.Model.fit`
/// passes (every key present; a missing or mistyped one raises a TypeError naming it).
#[derive(FromPyObject)]
#[pyo3(from_item_all)]
struct ModelArgs {
    method: String,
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
}

impl ModelArgs {
    fn to_core(&self) -> PyResult<ModelOptions> {
        Ok(ModelOptions {
            method: Method::parse(&self.method).map_err(to_py)?,
            n_bones: self.n_bones,
            kc: self.kc,
            kp: self.kp,
            beta: self.beta,
            max_influences: self.max_influences,
            refits: self.refits,
            sigma_scale: self.sigma_scale,
            translation_prior: self.translation_prior,
            kcca: KccaOptions { width_scale: self.kcca_width, regularization: self.kcca_regularization, components: None },
        })
    }
}

/// The fine-scale training options of `fit_detailed`, a dict like [`ModelArgs`].
#[derive(FromPyObject)]
#[pyo3(from_item_all)]
struct DetailArgs {
    levels: usize,
    smooth_iterations: usize,
    smooth_lambda: f64,
    smooth_mu: f64,
    smooth_normal_only: bool,
    detail_kcca_regularization: f64,
    detail_kcca_width: f64,
    max_ray_distance: f64,
    shrinkage: bool,
}

/// Parses a track CSV (the core's `track_format`): `(positions (F, K, 3), visible (F, K),
/// fps, labels or None)`; raises FormatError / InputError naming the line.
#[pyfunction]
fn parse_track_csv<'py>(py: Python<'py>, data: &[u8]) -> PyResult<(Bound<'py, PyArray3<f64>>, Bound<'py, PyArray2<bool>>, f64, Option<Vec<String>>)> {
    let t = py.allow_threads(|| Track::from_csv(data)).map_err(to_py)?;
    let (f, k) = (t.n_frames, t.n_points);
    let flat: Vec<f64> = t.positions.iter().flatten().copied().collect();
    let positions = numpy::ndarray::Array3::from_shape_vec((f, k, 3), flat).expect("F×K×3").into_pyarray(py);
    let visible = numpy::ndarray::Array2::from_shape_vec((f, k), t.visible).expect("F×K").into_pyarray(py);
    Ok((positions, visible, t.fps, t.labels))
}

/// Parses a skeleton file (the core's `skeleton_format`): `(joints as (name, control, parent)
/// tuples, end_effectors, labels or None)`; with `n_controls`, also checks every index and
/// the label count against a model of that many control points.
#[pyfunction]
#[pyo3(signature = (data, n_controls=None))]
fn parse_skeleton(data: &[u8], n_controls: Option<usize>) -> PyResult<(Vec<(String, usize, Option<usize>)>, Vec<usize>, Option<Vec<String>>)> {
    let s = SkeletonFile::from_json(data).map_err(to_py)?;
    if let Some(k) = n_controls {
        s.check_controls(k).map_err(to_py)?;
    }
    Ok((s.joints.into_iter().map(|j| (j.name, j.control, j.parent)).collect(), s.end_effectors, s.labels))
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
    m.add_function(wrap_pyfunction!(mesh_defects, m)?)?;
    m.add_function(wrap_pyfunction!(laplacian_smoothing, m)?)?;
    m.add_function(wrap_pyfunction!(register_scan, m)?)?;
    m.add_function(wrap_pyfunction!(fit_defaults, m)?)?;
    m.add_function(wrap_pyfunction!(surface_distances, m)?)?;
    m.add_function(wrap_pyfunction!(parse_track_csv, m)?)?;
    m.add_function(wrap_pyfunction!(parse_skeleton, m)?)?;
    m.add_class::<Model>()?;
    m.add_class::<Skeleton>()?;
    m.add("METHODS", Method::ALL.iter().map(|m| m.name()).collect::<Vec<_>>())?;
    m.add("DETAIL_MODES", DetailMode::ALL.iter().map(|m| m.name()).collect::<Vec<_>>())?;
    Ok(())
}
