"""Track synthesis: a trained model driven by a control-point track, and writing the frames.

The model lives in its rest frame (see :class:`sparsedeform.model.Model`); a track's positions
are passed to it as they are, so the track must be in that frame too (the demo hand's track
is: it shares the generator's palm-fixed frame with the examples).
"""

from __future__ import annotations

import contextlib
import os
import uuid
from pathlib import Path
from typing import Union

import numpy as np

from .errors import FormatError, InputError
from .formats import Track, save_mesh, save_mesh_sequence

__all__ = ["synthesize_track", "save_frames", "frame_paths", "check_frames_path", "FRAME_EXTENSIONS"]

#: Output extensions :func:`save_frames` writes: one ``.npz`` sequence, or one mesh per frame.
FRAME_EXTENSIONS = (".npz", ".obj", ".ply")

PathLike = Union[str, "os.PathLike[str]"]


def synthesize_track(model, track: Track, source: str = "track", *, details: bool = False,
                     mode: str = "predicted") -> np.ndarray:
    """Synthesise every frame of ``track`` with ``model``.

    Parameters
    ----------
    model : Model
        A trained model with K control points.
    track : Track
        (F, K, 3) positions in the model's rest frame; every point visible in every frame.
    source : str
        Where the track came from, for error messages.
    details, mode
        With ``details=True`` (a model trained with details) the detailed meshes of ``mode``
        (see :meth:`Model.synthesize`), on :attr:`Model.detailed_faces`.

    Returns
    -------
    (F, V, 3) float64 vertices ((F, V', 3) detailed).

    Raises
    ------
    InputError
        The track has a different number of points than the model has controls, or some
        points are not visible (gap filling from a capture is ``animate --mode capture``'s job).
    """
    k = len(model.controls)
    if track.n_points != k:
        raise InputError(f"{source}: the track has {track.n_points} points per frame, but the model "
                         f"has {k} control points")
    hidden = np.flatnonzero(~track.visible.all(axis=1))
    if hidden.size:
        shown = ", ".join(str(int(f)) for f in hidden[:8]) + (", ..." if hidden.size > 8 else "")
        raise InputError(
            f"{source}: control points are missing (not visible) in {hidden.size} of {track.n_frames} "
            f"frames ({shown}); synth needs every point in every frame; filling gaps of a capture "
            f"comes with `sparsedeform animate --mode capture`")
    return model.synthesize(track.positions, details=details, mode=mode) if details else model.synthesize(track.positions)


def check_frames_path(path: PathLike) -> Path:
    """Fail early (before any work) on an output path :func:`save_frames` cannot write."""
    target = Path(path)
    if target.suffix.lower() not in FRAME_EXTENSIONS:
        raise FormatError(f"{target}: unknown output extension {target.suffix!r} "
                          f"(expected {', '.join(FRAME_EXTENSIONS)})")
    if not target.parent.is_dir():
        raise FormatError(f"cannot write {target}: folder {target.parent} does not exist")
    return target


def frame_paths(path: PathLike, n_frames: int) -> list[Path]:
    """The files :func:`save_frames` writes for ``n_frames`` mesh frames at ``path``.

    One frame: ``path`` itself; several: ``stem_0000.ext``, ``stem_0001.ext``, ... beside it
    (at least four digits, more when needed, so the names sort in frame order).
    """
    target = Path(path)
    if target.suffix.lower() == ".npz" or n_frames == 1:
        return [target]
    width = max(4, len(str(n_frames - 1)))
    return [target.with_name(f"{target.stem}_{i:0{width}d}{target.suffix}") for i in range(n_frames)]


def save_frames(path: PathLike, vertices, faces) -> list[Path]:
    """Write synthesised frames by the extension of ``path``.

    ``.npz``: one sequence (``vertices`` F × V × 3, ``faces``; see
    :func:`~sparsedeform.formats.save_mesh_sequence`). ``.obj``/``.ply``: one mesh per frame,
    named as :func:`frame_paths` says. Every file is first written under a hidden temporary
    name and all are moved into place only once all are written, so a failure leaves none.

    Parameters
    ----------
    vertices : (F, V, 3) or (V, 3) float
    faces : (T, 3) int

    Returns
    -------
    The paths written, in frame order.
    """
    target = check_frames_path(path)
    v = np.asarray(vertices)
    if v.ndim == 2:
        v = v[None]
    if target.suffix.lower() == ".npz":
        save_mesh_sequence(target, v, faces)
        return [target]
    bad = ~np.isfinite(v).all(axis=(1, 2))
    if bad.any():
        raise InputError(f"{target}: frame {int(np.flatnonzero(bad)[0])} has non-finite vertices")
    paths = frame_paths(target, len(v))
    staged: list[tuple[Path, Path]] = []
    try:
        for p, frame in zip(paths, v):
            temp = p.with_name(f".{p.stem}.{uuid.uuid4().hex[:12]}.part{p.suffix}")
            staged.append((temp, p))
            save_mesh(temp, frame, faces)
        _replace_all(staged)
    except BaseException:
        for temp, _ in staged:
            with contextlib.suppress(OSError):
                temp.unlink()
        raise
    return paths


def _replace_all(staged: list[tuple[Path, Path]]) -> None:
    """Move every ``temp`` onto its ``target``, all or none.

    The existing targets are first moved aside under hidden names; if any move fails (a
    folder in the way, a permission), everything done so far is undone, so the old frames
    are all still there and none of the new ones is.
    """
    for _, target in staged:
        if target.is_dir():
            raise FormatError(f"cannot write {target}: it is a folder")
    aside: list[tuple[Path, Path]] = []
    placed: list[Path] = []
    try:
        for _, target in staged:
            if target.exists():
                backup = target.with_name(f".{target.name}.{uuid.uuid4().hex[:12]}.old")
                os.replace(target, backup)
                aside.append((backup, target))
        for temp, target in staged:
            os.replace(temp, target)
            placed.append(target)
    except OSError as exc:
        for target in placed:
            with contextlib.suppress(OSError):
                target.unlink()
        for backup, target in aside:
            with contextlib.suppress(OSError):
                os.replace(backup, target)
        raise FormatError(f"cannot write {staged[len(placed)][1] if len(placed) < len(staged) else staged[0][1]}: "
                          f"{exc.strerror or exc} (no frame was changed)") from None
    for backup, _ in aside:
        with contextlib.suppress(OSError):
            backup.unlink()
