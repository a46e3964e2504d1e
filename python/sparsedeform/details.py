"""The fine-scale layer's Python side: detail sources, detail modes and the normal-angle measure.

A model trained with details (:meth:`sparsedeform.Model.fit` with ``details=``) synthesises,
besides its base mesh, a detailed mesh: the base Loop-subdivided ``subdivisions`` times and
displaced along its normals by per-vertex displacements regressed from the control points
(the paper's §5, §6.2 and Eq. 4). Detail comes from one of two sources:

- ``details="smooth"``: the examples themselves. Each is smoothed (Taubin λ|μ, control
  points pinned); the large-scale model is trained on the smooth bases and the detail is
  what smoothing removed.
- separate high-res meshes, one per example (an :class:`ExampleSet`, a path to one, or a
  list/array of vertex arrays with ``detail_faces``), of any topology: displacements are
  measured by ray casting, or directly when the mesh has the subdivided base's topology
  (the demo hand's ``details.npz``).
"""

from __future__ import annotations

import os
from typing import Optional, Sequence, Union

import numpy as np

from . import _core
from .errors import InputError
from .formats import ExampleSet, load_examples

__all__ = ["DETAIL_MODES", "DEFAULT_DETAIL_MODE", "DetailMeshes", "resolve_details", "check_detail_mode",
           "normal_angles", "mean_normal_angle", "smooth_mesh", "local_normal_angles"]

#: Every detail mode: ``predicted`` (the paper, §6.2), ``static`` (the reference pose's
#: displacements, Fig. 8), ``cascaded`` (regressed from the predicted bone transforms,
#: Fig. 7c), ``none`` (the subdivided base).
DETAIL_MODES: tuple[str, ...] = tuple(_core.DETAIL_MODES)
DEFAULT_DETAIL_MODE = "predicted"


class DetailMeshes:
    """High-res meshes, one per example: ``vertices`` list of (V_f, 3), ``faces`` list of (T_f, 3)."""

    def __init__(self, vertices: Sequence[np.ndarray], faces: Sequence[np.ndarray], source: str = "<memory>"):
        self.vertices = [np.ascontiguousarray(v, dtype=np.float64) for v in vertices]
        self.faces = [np.ascontiguousarray(f, dtype=np.int64) for f in faces]
        self.source = source
        if len(self.vertices) != len(self.faces):
            raise InputError(f"{source}: {len(self.vertices)} detail vertex arrays but {len(self.faces)} face arrays")
        for i, (v, f) in enumerate(zip(self.vertices, self.faces)):
            if v.ndim != 2 or v.shape[1] != 3:
                raise InputError(f"{source}: detail mesh {i} vertices must have shape (V, 3), got {v.shape}")
            if f.ndim != 2 or f.shape[1] != 3:
                raise InputError(f"{source}: detail mesh {i} faces must have shape (T, 3), got {f.shape}")
            bad = ~np.isfinite(v).all(axis=1)
            if bad.any():
                raise InputError(f"{source}: detail mesh {i} has a non-finite coordinate at vertex {int(np.flatnonzero(bad)[0])}")

    def __len__(self) -> int:
        return len(self.vertices)


def resolve_details(details, n_frames: int, detail_faces=None) -> Union[None, str, DetailMeshes]:
    """``None``, ``"smooth"`` or :class:`DetailMeshes` (one per example) from what a caller gave.

    ``details`` may be ``None``, ``"smooth"``, an :class:`ExampleSet`, a path to an example
    set, a :class:`DetailMeshes`, an (F, V', 3) array or a list of (V', 3) arrays (both with
    ``detail_faces``: one (T', 3) array shared by all, or one per example).
    """
    if details is None:
        return None
    if isinstance(details, str) and details == "smooth":
        return "smooth"
    if isinstance(details, (str, os.PathLike)):
        details = load_examples(details)
    if isinstance(details, ExampleSet):
        meshes = DetailMeshes(list(details.vertices), [details.faces] * details.n_frames, details.source)
    elif isinstance(details, DetailMeshes):
        meshes = details
    else:
        if detail_faces is None:
            raise InputError("detail_faces are required when details are given as arrays")
        vs = list(np.asarray(details, dtype=np.float64)) if isinstance(details, np.ndarray) else list(details)
        fs = detail_faces if isinstance(detail_faces, (list, tuple)) else [detail_faces] * len(vs)
        meshes = DetailMeshes(vs, fs)
    if len(meshes) != n_frames:
        raise InputError(f"{meshes.source}: {len(meshes)} detail meshes for {n_frames} examples "
                         f"(one detail mesh per example is needed)")
    return meshes


def check_detail_mode(mode: str) -> str:
    """``mode`` if it is one of :data:`DETAIL_MODES`, else an InputError naming them."""
    if mode not in DETAIL_MODES:
        raise InputError(f"unknown detail mode {mode!r}; choose one of {', '.join(DETAIL_MODES)}")
    return mode


def normal_angles(predicted, truth, faces) -> np.ndarray:
    """Angle in degrees between the vertex normals of two meshes of one topology, (V,).

    Normals are angle-weighted (:func:`sparsedeform.vertex_normals`); a vertex with a zero
    normal in either mesh counts as 90°.
    """
    a, b = _core_normals(predicted, faces), _core_normals(truth, faces)
    # atan2 of |a × b| and a·b: accurate near 0° and 180°, unlike arccos.
    angles = np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.einsum("ij,ij->i", a, b)))
    degenerate = (np.einsum("ij,ij->i", a, a) == 0) | (np.einsum("ij,ij->i", b, b) == 0)
    angles[degenerate] = 90.0
    return angles


def _core_normals(vertices, faces, weighting: str = "angle") -> np.ndarray:
    """Unit vertex normals (V, 3), angle-weighted unless ``weighting="area"``."""
    return _core.vertex_normals(np.ascontiguousarray(vertices, dtype=np.float64),
                                np.ascontiguousarray(faces, dtype=np.int64), weighting)


def mean_normal_angle(predicted, truth, faces, vertices: Optional[np.ndarray] = None) -> float:
    """Mean of :func:`normal_angles`, over ``vertices`` (indices) or all."""
    a = normal_angles(predicted, truth, faces)
    return float(np.mean(a if vertices is None else a[vertices]))


def smooth_mesh(vertices, faces, fixed=(), *, iterations: int = 10, lambda_: float = 0.5, mu: float = -0.53,
                normal_only: bool = True) -> np.ndarray:
    """The ``"smooth"`` source's base of one mesh (V, 3): Taubin λ|μ smoothing, ``fixed`` pinned."""
    return _core.taubin_smooth(np.ascontiguousarray(vertices, dtype=np.float64),
                               np.ascontiguousarray(faces, dtype=np.int64), [int(i) for i in fixed],
                               int(iterations), float(lambda_), float(mu), bool(normal_only))


def local_normal_angles(pred_normals, pred_base_normals, truth_normals, truth_base_normals) -> np.ndarray:
    """Angles (degrees, (V,)) between the detail normals of prediction and truth, each taken in
    the frame of its own smooth base: the predicted normal is turned by the smallest rotation
    that takes its base's normal onto the truth base's normal, then compared with the truth's.

    This isolates the detail (the wrinkles) from the large-scale error: no detail gives the
    truth's own detail tilt, perfect detail gives 0 whatever the base error.
    """
    a = _unit(pred_base_normals)
    b = _unit(truth_base_normals)
    v = np.asarray(pred_normals, dtype=np.float64)
    c = np.einsum("ij,ij->i", a, b)[:, None]
    k = np.cross(a, b)
    with np.errstate(divide="ignore", invalid="ignore"):
        turned = v * c + np.cross(k, v) + k * np.einsum("ij,ij->i", k, v)[:, None] / (1.0 + c)
    flip = c[:, 0] <= -1.0 + 1e-12
    turned[flip] = -v[flip]
    t = np.asarray(truth_normals, dtype=np.float64)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(turned, t), axis=1), np.einsum("ij,ij->i", turned, t)))


def _unit(n) -> np.ndarray:
    n = np.asarray(n, dtype=np.float64)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
