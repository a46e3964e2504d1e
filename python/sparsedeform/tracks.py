"""Control-point tracks for driving a model: files, resampling, keyframes, motion capture (§8).

A :class:`~sparsedeform.formats.Track` holds F frames of K points with a per-point ``visible``
flag, a rate and optional labels. This module reads and writes them (the project's ``.npz`` and
``.csv`` formats of :mod:`sparsedeform.formats`, and C3D motion-capture files through the
``c3d`` package), resamples them to another rate (the paper captured at 120 Hz and drove its
models at 30 Hz), interpolates a few keyframes into a track, and maps captured marker labels
onto a model's control points.

Marker mapping files (:func:`load_mapping`, :func:`save_mapping`) are JSON::

    {"format": "sparsedeform-markers", "version": 1,
     "controls": ["LTHM", "LIDX", ...],          # K marker labels, control k first
     "alignment": ["LBK1", "LBK2", "LIDX", ...]}  # >= 3 stable markers for the rigid alignment
     "reference": {"LBK1": [x, y, z], ...}        # optional

``controls[k]`` names the marker that drives control point ``k``. ``alignment`` names the
markers whose rigid motion is removed per frame (the paper used four on the back of the hand).
An alignment marker that also drives a control has the model's rest position of that control
as its reference position; any other needs its position in the model's rest frame in
``reference``.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
import warnings
from pathlib import Path
from typing import Any, Optional, Sequence, Union

import numpy as np

from .errors import FormatError, InputError
from .formats import Track, atomic_write, load_track, save_track

__all__ = [
    "Track", "load", "save", "resample", "interpolate", "from_c3d", "to_c3d",
    "MarkerMapping", "load_mapping", "save_mapping", "TRACK_EXTENSIONS",
]

PathLike = Union[str, "os.PathLike[str]"]

#: Extensions :func:`load` reads: the project's own formats and C3D.
TRACK_EXTENSIONS = (".npz", ".csv", ".c3d")

_MAPPING_FORMAT = "sparsedeform-markers"


# --------------------------------------------------------------------------------------------
# Files


def load(path: PathLike, *, scale: float = 1.0) -> Track:
    """Read a track: ``.npz``/``.csv`` (:func:`sparsedeform.load_track`) or ``.c3d`` (:func:`from_c3d`).

    ``scale`` multiplies C3D coordinates (e.g. ``0.001`` for millimetres to metres); the
    project's formats are read as they are.
    """
    p = Path(path)
    if p.suffix.lower() == ".c3d":
        return from_c3d(p, scale=scale)
    if p.suffix.lower() not in TRACK_EXTENSIONS:
        raise FormatError(f"{p}: unknown track extension {p.suffix!r} (expected {', '.join(TRACK_EXTENSIONS)})")
    return load_track(p)


def save(path: PathLike, track: Track) -> None:
    """Write a track by extension: ``.npz``/``.csv`` (:func:`sparsedeform.save_track`) or ``.c3d``."""
    p = Path(path)
    if p.suffix.lower() == ".c3d":
        to_c3d(p, track)
    else:
        save_track(p, track)


def _import_c3d():
    try:
        import c3d  # noqa: PLC0415
    except ImportError:  # pragma: no cover - c3d is a dependency
        raise FormatError("reading C3D files needs the 'c3d' package (pip install c3d)") from None
    return c3d


def from_c3d(path: PathLike, *, scale: float = 1.0) -> Track:
    """Read the 3D markers of a C3D file into a :class:`Track`.

    Labels come from ``POINT:LABELS`` (stripped), the rate from ``POINT:RATE``, and a marker
    is visible in a frame when its residual is non-negative (C3D marks a lost marker with a
    residual of -1); invisible positions are NaN. Analog channels are ignored.

    Parameters
    ----------
    path : path to a ``.c3d`` file
    scale : float
        Multiplies every coordinate (C3D files are usually in millimetres).

    Raises
    ------
    FormatError
        Missing, unreadable or corrupt file, or one without 3D points.
    """
    c3d = _import_c3d()
    p = Path(path)
    if not p.is_file():
        raise FormatError(f"{p}: no such file")
    if not (np.isfinite(scale) and scale > 0):
        raise InputError(f"C3D scale must be finite and positive, got {scale!r}")
    try:
        with open(p, "rb") as handle, warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "No analog data found in file." and the like
            reader = c3d.Reader(handle)
            n_points = int(reader.point_used)
            rate = float(reader.point_rate)
            labels = [str(s).strip() for s in reader.point_labels][:n_points]
            n_frames = _c3d_frames(reader, p)
            positions, visible = [], []
            for _, points, _ in itertools.islice(reader.read_frames(copy=True), n_frames):
                points = np.asarray(points, dtype=np.float64)
                ok = points[:, 3] >= 0
                xyz = np.where(ok[:, None], points[:, :3] * scale, np.nan)
                positions.append(xyz)
                visible.append(ok)
    except FormatError:
        raise
    except Exception as exc:  # the c3d package raises ValueError, struct.error, AssertionError...
        raise FormatError(f"{p}: not a readable C3D file ({type(exc).__name__}: {exc})") from None
    if n_points == 0 or not positions:
        raise FormatError(f"{p}: the C3D file holds no 3D points or no frames")
    if len(labels) != n_points or len(set(labels)) != n_points or not all(labels):
        labels = None  # missing, empty or repeated labels: the markers are known by column only
    try:
        return Track(np.stack(positions), np.stack(visible), rate, labels)
    except InputError as exc:
        raise InputError(f"{p}: {str(exc).removeprefix('track: ')}") from None


def _c3d_frames(reader, path: Path) -> int:
    """The number of frames of a C3D file, checked against the bytes it holds.

    The header's last frame is a 16-bit field: 0xFFFF there means "see the parameters", so
    ``POINT:FRAMES`` then gives the count when it is smaller (rather than reading the zero
    padding of the last 512-byte block as frames). A file that holds fewer frames than it
    claims is truncated and refused, instead of silently reading what is there.
    """
    n = int(reader.frame_count)
    if int(reader.header.last_frame) == 0xFFFF:
        param = reader.get("POINT:FRAMES")
        if param is not None:
            stated = int(param.float_value) if param.bytes_per_element >= 4 else int(param.uint16_value)
            if 0 < stated < n:
                n = stated
    if n < 1:
        raise FormatError(f"{path}: the C3D header gives {n} frames")
    word = 4 if reader.point_scale < 0 else 2
    frame_bytes = word * (4 * int(reader.point_used) + int(reader.analog_used) * int(reader.analog_per_frame))
    data = os.path.getsize(path) - (int(reader.header.data_block) - 1) * 512
    held = data // frame_bytes if frame_bytes > 0 else n
    if held < n:
        raise FormatError(f"{path}: the C3D file is truncated: its header gives {n} frames, but it holds data for {max(held, 0)}")
    return n


def to_c3d(path: PathLike, track: Track, *, scale: float = 1.0) -> None:
    """Write ``track`` as a C3D file (float points, atomically), the inverse of :func:`from_c3d`.

    Coordinates are divided by ``scale`` and stored as 32-bit floats (C3D's float format), so
    a round trip is exact for float32 values; invisible markers get residual -1.
    """
    c3d = _import_c3d()
    if not (np.isfinite(scale) and scale > 0):
        raise InputError(f"C3D scale must be finite and positive, got {scale!r}")
    labels = track.labels or [f"M{k:03d}" for k in range(track.n_points)]
    writer = c3d.Writer(point_rate=float(track.fps), point_scale=-1.0)
    writer.set_point_labels(labels)
    empty = np.zeros((0, 0), dtype=np.float32)
    frames = []
    for pos, vis in zip(track.positions, track.visible):
        pts = np.zeros((track.n_points, 5), dtype=np.float32)
        pts[:, :3] = np.where(vis[:, None], pos / scale, 0.0)
        pts[:, 3] = np.where(vis, 0.0, -1.0)
        frames.append((pts, empty))
    writer.add_frames(frames)
    with atomic_write(path) as tmp, open(tmp, "wb") as handle, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        writer.write(handle)


# --------------------------------------------------------------------------------------------
# Resampling and keyframes


# The most (frame, point) samples resample makes (about 1.6 GB less than that in memory).
MAX_RESAMPLED_SLOTS = 20_000_000


def resample(track: Track, fps: float) -> Track:
    """The track at another rate, over the same time span (frame 0 stays at time 0).

    Each point is interpolated by a cubic spline through its visible frames (linear with two,
    constant with one). Output frames at the time of an input frame copy that frame exactly
    (so 120 Hz to 30 Hz keeps every fourth frame as it is). A point is visible in an output
    frame when it is visible in the input frames on both sides of that time.

    Parameters
    ----------
    track : Track
    fps : float
        The new rate, > 0.
    """
    if isinstance(fps, bool) or not np.isfinite(fps) or fps <= 0:
        raise InputError(f"resample: fps must be a finite number > 0, got {fps!r}")
    ratio = track.fps / float(fps)  # input frames per output frame
    last = track.n_frames - 1
    n_out = int(np.floor(last / ratio + 1e-9)) + 1
    if n_out * track.n_points > MAX_RESAMPLED_SLOTS:
        raise InputError(f"resample: {float(fps):g} fps would make {n_out} frames of {track.n_points} points from "
                         f"{track.n_frames} frames at {track.fps:g} fps (at most {MAX_RESAMPLED_SLOTS} point samples)")
    s = np.arange(n_out) * ratio  # output times in input-frame units
    nearest = np.rint(s)
    exact = np.abs(s - nearest) < 1e-9
    s = np.where(exact, nearest, s)
    lo = np.clip(np.floor(s).astype(np.int64), 0, last)
    hi = np.clip(np.ceil(s).astype(np.int64), 0, last)
    visible = track.visible[lo] & track.visible[hi]
    positions = np.full((n_out, track.n_points, 3), np.nan)
    frames = np.arange(track.n_frames, dtype=np.float64)
    for k in range(track.n_points):
        seen = np.flatnonzero(track.visible[:, k])
        if seen.size:
            positions[:, k] = _spline(frames[seen], track.positions[seen, k], s)
    copy = exact & (lo == hi)
    positions[copy] = track.positions[lo[copy]]
    positions[~visible] = np.nan
    return Track(positions, visible, float(fps), track.labels)


def _spline(t: np.ndarray, y: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Values (Q, 3) at ``query`` of a natural cubic spline through (t, y); clamped outside."""
    from scipy.interpolate import CubicSpline

    q = np.clip(query, t[0], t[-1])
    if len(t) == 1:
        return np.repeat(y[:1], len(q), axis=0)
    if len(t) == 2:
        w = ((q - t[0]) / (t[1] - t[0]))[:, None]
        return (1 - w) * y[0] + w * y[1]
    return CubicSpline(t, y, axis=0, bc_type="natural")(q)


def interpolate(key_frames, key_positions, fps: float, *, key_visible=None, labels=None,
                n_frames: Optional[int] = None) -> Track:
    """A track from a few keyframes, by natural cubic splines (§8, keyframe animation).

    Parameters
    ----------
    key_frames : (N,) int
        Strictly increasing frame numbers of the keys (>= 0).
    key_positions : (N, K, 3) float
        The positions at the keys.
    fps : float
        The track's rate.
    key_visible : (N, K) bool, optional
        Which points are keyed at each key (all by default): each point is interpolated
        through its own keys only, and held constant before its first and after its last.
    labels : K str, optional
    n_frames : int, optional
        Length of the track; default: up to the last key.

    Returns
    -------
    Track
        Every point visible in every frame; at every key frame its keyed points are exactly the
        given positions.
    """
    frames = np.asarray(key_frames)
    if frames.ndim != 1 or frames.size == 0 or frames.dtype.kind not in "iu":
        raise InputError(f"key frames must be a non-empty 1-D integer array, got {frames.dtype} {frames.shape}")
    if frames[0] < 0 or np.any(np.diff(frames) <= 0):
        raise InputError(f"key frames must be >= 0 and strictly increasing, got {frames.tolist()}")
    pos = np.asarray(key_positions, dtype=np.float64)
    if pos.ndim != 3 or pos.shape[0] != frames.size or pos.shape[2] != 3:
        raise InputError(f"key positions must have shape ({frames.size}, K, 3), got {pos.shape}")
    vis = np.ones(pos.shape[:2], dtype=bool) if key_visible is None else np.asarray(key_visible)
    if vis.shape != pos.shape[:2] or vis.dtype != bool:
        raise InputError(f"key_visible must be a boolean ({frames.size}, {pos.shape[1]}) array, got {vis.dtype} {vis.shape}")
    bad = vis & ~np.isfinite(pos).all(axis=2)
    if bad.any():
        i, k = np.argwhere(bad)[0]
        raise InputError(f"key {i} (frame {frames[i]}) of point {k} is not finite")
    unkeyed = np.flatnonzero(~vis.any(axis=0))
    if unkeyed.size:
        raise InputError(f"point {int(unkeyed[0])} has no key")
    n = int(frames[-1]) + 1 if n_frames is None else int(n_frames)
    if n < frames[-1] + 1:
        raise InputError(f"n_frames {n} ends before the last key (frame {int(frames[-1])})")
    query = np.arange(n, dtype=np.float64)
    out = np.empty((n, pos.shape[1], 3))
    for k in range(pos.shape[1]):
        mine = np.flatnonzero(vis[:, k])
        out[:, k] = _spline(frames[mine].astype(np.float64), pos[mine, k], query)
        out[frames[mine], k] = pos[mine, k]  # exactly, whatever the spline's rounding
        out[: frames[mine[0]], k] = pos[mine[0], k]  # held before the first key and after the last
        out[frames[mine[-1]] + 1:, k] = pos[mine[-1], k]
    return Track(out, np.ones((n, pos.shape[1]), dtype=bool), fps, labels)


# --------------------------------------------------------------------------------------------
# Marker mappings


@dataclasses.dataclass(frozen=True)
class MarkerMapping:
    """Which captured marker drives which control point, and which align the capture.

    Attributes
    ----------
    controls : list of K str
        ``controls[k]``: the label of the marker driving control point k.
    alignment : list of str
        Three or more labels of stable markers whose rigid motion is removed per frame; empty
        for a capture already in the model's frame.
    reference : dict label -> (3,) float
        Rest-frame positions of alignment markers that drive no control.
    """

    controls: list
    alignment: list = dataclasses.field(default_factory=list)
    reference: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        for name, labels in (("controls", self.controls), ("alignment", self.alignment)):
            if isinstance(labels, str) or not all(isinstance(x, str) and x for x in labels):
                raise InputError(f"marker mapping: {name} must be a list of non-empty labels")
            dup = sorted({x for x in labels if list(labels).count(x) > 1})
            if dup:
                raise InputError(f"marker mapping: {name} lists {dup[0]!r} twice")
        if not self.controls:
            raise InputError("marker mapping: no control markers")
        if self.alignment and len(self.alignment) < 3:
            raise InputError(f"marker mapping: rigid alignment needs at least 3 markers, got {len(self.alignment)}")
        ref = {}
        for label, xyz in dict(self.reference).items():
            v = np.asarray(xyz, dtype=np.float64)
            if v.shape != (3,) or not np.isfinite(v).all():
                raise InputError(f"marker mapping: reference position of {label!r} must be 3 finite numbers")
            ref[str(label)] = v
        missing = [x for x in self.alignment if x not in self.controls and x not in ref]
        if missing:
            raise InputError(f"marker mapping: alignment marker {missing[0]!r} drives no control and has no "
                             "reference position (give it under \"reference\")")
        object.__setattr__(self, "controls", list(self.controls))
        object.__setattr__(self, "alignment", list(self.alignment))
        object.__setattr__(self, "reference", ref)

    def columns(self, labels: Optional[Sequence[str]], names: Sequence[str], source: str) -> list[int]:
        """Track columns of the markers ``names``; InputError naming any label not captured."""
        if labels is None:
            raise InputError(f"{source}: the track has no labels, so a marker mapping cannot be applied")
        where = {label: i for i, label in enumerate(labels)}
        missing = [x for x in names if x not in where]
        if missing:
            shown = ", ".join(repr(x) for x in missing[:5]) + (", ..." if len(missing) > 5 else "")
            raise InputError(f"{source}: marker(s) {shown} of the mapping are not in the track "
                             f"(it has {len(labels)} labels)")
        return [where[x] for x in names]

    def reference_positions(self, rest_controls: np.ndarray) -> np.ndarray:
        """(A, 3) rest-frame positions of the alignment markers, given the model's rest controls (K, 3)."""
        index = {label: k for k, label in enumerate(self.controls)}
        return np.array([rest_controls[index[x]] if x in index else self.reference[x] for x in self.alignment])


def load_mapping(path: PathLike) -> MarkerMapping:
    """Read a marker mapping JSON file (see the module docstring)."""
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FormatError(f"{p}: no such marker mapping file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise FormatError(f"{p}: not a JSON marker mapping ({exc})") from None
    if not isinstance(data, dict) or data.get("format") != _MAPPING_FORMAT:
        raise FormatError(f"{p}: not a marker mapping (expected \"format\": \"{_MAPPING_FORMAT}\")")
    if data.get("version") != 1:
        raise FormatError(f"{p}: unknown marker mapping version {data.get('version')!r} (this reads 1)")
    if not isinstance(data.get("controls"), list):
        raise FormatError(f"{p}: \"controls\" must be a list of marker labels")
    try:
        return MarkerMapping(data["controls"], data.get("alignment", []), data.get("reference", {}))
    except InputError as exc:
        raise InputError(f"{p}: {str(exc).removeprefix('marker mapping: ')}") from None


def save_mapping(path: PathLike, mapping: MarkerMapping) -> None:
    """Write a marker mapping as JSON, atomically."""
    data: dict[str, Any] = {"format": _MAPPING_FORMAT, "version": 1, "controls": mapping.controls,
                            "alignment": mapping.alignment}
    if mapping.reference:
        data["reference"] = {k: v.tolist() for k, v in mapping.reference.items()}
    with atomic_write(path) as tmp:
        Path(tmp).write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")
