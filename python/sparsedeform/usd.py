"""Time-sampled USD meshes (``usd-core``), for opening animations in Blender, Houdini or Maya.

``usd-core`` is an optional extra (``pip install 'sparsedeform[usd]'``); without it writing
USD is a clear :class:`~sparsedeform.errors.FormatError`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Union

import numpy as np

from .errors import FormatError, InputError
from .formats import atomic_write

__all__ = ["save_usd", "USD_EXTENSIONS", "usd_available"]

PathLike = Union[str, "os.PathLike[str]"]

#: Extensions :func:`save_usd` writes (``.usd`` and ``.usdc`` binary crate, ``.usda`` text).
USD_EXTENSIONS = (".usd", ".usda", ".usdc")


def usd_available() -> bool:
    """Whether ``usd-core`` (the ``pxr`` package) can be imported."""
    try:
        import pxr.Usd  # noqa: F401, PLC0415
    except ImportError:
        return False
    return True


def new_stage(tmp: Path, target: Path, fps: float, n_frames: int):
    """A new USD layer at ``tmp`` (its extension, as ``target``'s, picks the file format) and its
    stage: Y up, metres per unit 1, ``n_frames`` time codes from 0 at ``fps``."""
    Sdf, Usd, UsdGeom, _ = _pxr()
    layer = Sdf.Layer.CreateNew(str(tmp), args={"format": "usda"} if target.suffix.lower() == ".usda" else {})
    if layer is None:
        raise FormatError(f"cannot create the USD layer {tmp}")
    stage = Usd.Stage.Open(layer)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetTimeCodesPerSecond(float(fps))
    stage.SetFramesPerSecond(float(fps))
    stage.SetStartTimeCode(0)
    stage.SetEndTimeCode(max(n_frames - 1, 0))
    return layer, stage


def _pxr():
    try:
        from pxr import Sdf, Usd, UsdGeom, Vt  # noqa: PLC0415
    except ImportError:
        raise FormatError("writing USD needs the 'usd-core' package: pip install 'sparsedeform[usd]' "
                          "(or pip install usd-core)") from None
    return Sdf, Usd, UsdGeom, Vt


def save_usd(path: PathLike, vertices, faces, fps: float, *, name: str = "mesh") -> None:
    """Write frames of one mesh as a USD stage with time-sampled points, atomically.

    Parameters
    ----------
    path : ``.usd``, ``.usda`` or ``.usdc``
    vertices : (F, V, 3) float
        One time sample per frame, at time codes 0..F-1.
    faces : (T, 3) int
    fps : float
        The stage's time codes (and frames) per second.
    name : str
        The mesh prim, ``/<name>`` (Y is up, metres per unit 1).
    """
    target = Path(path)
    if target.suffix.lower() not in USD_EXTENSIONS:
        raise FormatError(f"{target}: unknown USD extension {target.suffix!r} (expected {', '.join(USD_EXTENSIONS)})")
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim == 2:
        v = v[None]
    f = np.asarray(faces)
    if v.ndim != 3 or v.shape[2] != 3 or len(v) == 0:
        raise InputError(f"{target}: vertices must have shape (F, V, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or f.dtype.kind not in "iu" or (f.size and (f.min() < 0 or f.max() >= v.shape[1])):
        raise InputError(f"{target}: faces must be (T, 3) indices into {v.shape[1]} vertices")
    bad = ~np.isfinite(v).all(axis=(1, 2))
    if bad.any():
        raise InputError(f"{target}: frame {int(np.flatnonzero(bad)[0])} has non-finite vertices")
    if not (np.isfinite(fps) and fps > 0):
        raise InputError(f"{target}: fps must be finite and positive, got {fps!r}")
    _, _, UsdGeom, Vt = _pxr()
    with atomic_write(target) as tmp:
        layer, stage = new_stage(tmp, target, fps, len(v))
        mesh = UsdGeom.Mesh.Define(stage, f"/{name}")
        stage.SetDefaultPrim(mesh.GetPrim())
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        mesh.CreateFaceVertexCountsAttr(Vt.IntArray([3] * len(f)))
        mesh.CreateFaceVertexIndicesAttr(Vt.IntArray(f.reshape(-1).astype(np.int32).tolist()))
        points = mesh.CreatePointsAttr()
        extent = mesh.CreateExtentAttr()
        for i, frame in enumerate(v):
            points.Set(Vt.Vec3fArray.FromNumpy(frame.astype(np.float32)), float(i))
            extent.Set(Vt.Vec3fArray.FromNumpy(np.stack([frame.min(axis=0), frame.max(axis=0)]).astype(np.float32)), float(i))
        layer.Save()
        del stage, layer
