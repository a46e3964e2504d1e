"""``sparsedeform info``: a readable description of any file or folder the package knows."""

from __future__ import annotations

import json
import stat
from pathlib import Path

import numpy as np

from .errors import FormatError

# Files of a generated hand folder, then of a demo output folder, described in this order.
_KNOWN = ("examples.npz", "details.npz", "skeleton.json", "track.npz", "truth.npz",
          "hand.model", "synth.npz", "report.json")
# The first bytes of every model file (see Model.save).
_MODEL_MAGIC = b"SPDFMODL"


def describe(path) -> str:
    """A multi-line description of ``path``; raises FormatError for what it cannot read."""
    p = Path(path)
    if not p.exists():
        raise FormatError(f"{p}: no such file or folder")
    if not p.is_dir() and not stat.S_ISREG(p.stat().st_mode):
        raise FormatError(f"{p}: not a regular file (a FIFO, a device or a socket)")
    if p.is_dir():
        known = [p / k for k in _KNOWN if (p / k).exists()]
        lines = [f"{k.name}: {_describe_file(k)}" for k in known]
        if "hand.model" in {k.name for k in known} and (p / "hand").is_dir():
            # A demo output folder: its generated data set sits in hand/.
            lines = [f"hand/{line}" for line in describe(p / "hand").splitlines()] + lines
        if lines:
            return "\n".join(lines)
        return f"{p}: {_describe_examples(p)}"
    return f"{p.name}: {_describe_file(p)}"


def _describe_file(p: Path) -> str:
    suffix = p.suffix.lower()
    if suffix == ".model" or _has_model_magic(p):
        return _describe_model(p)
    if suffix == ".npz":
        return _describe_npz(p)
    if suffix == ".json":
        return _describe_json(p)
    if suffix in (".obj", ".ply"):
        return _describe_examples(p)
    if suffix == ".csv":
        from .formats import load_track

        return _track_line(load_track(p))
    if suffix == ".c3d":
        from .tracks import from_c3d

        return "C3D capture: " + _track_line(from_c3d(p))
    if suffix == ".txt":
        lines = [ln.split("#", 1)[0].split() for ln in _text(p, "control-point file").splitlines()]
        entries = [ln for ln in lines if ln]
        labelled = sum(len(ln) > 1 for ln in entries)
        return f"control points: {len(entries)} indices ({labelled} labelled)"
    raise FormatError(f"{p}: unknown file type {suffix!r} (expected .model, .npz, .obj, .ply, .csv, .c3d, .json or .txt)")


def _text(p: Path, what: str) -> str:
    """The UTF-8 text of a regular file; FormatError naming ``what`` otherwise."""
    from .formats import read_file_bytes

    try:
        return read_file_bytes(p, what).decode("utf-8")
    except UnicodeDecodeError as e:
        raise FormatError(f"{p}: not a {what}: not UTF-8 text ({e.reason} at byte {e.start})") from None


def _has_model_magic(p: Path) -> bool:
    if not p.is_file():
        return False
    try:
        with open(p, "rb") as fh:
            return fh.read(len(_MODEL_MAGIC)) == _MODEL_MAGIC
    except OSError:
        return False


def _describe_model(p: Path) -> str:
    from .model import Model

    m = Model.load(p)
    options = dict(m.options, beta=m.beta)
    opts = ", ".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in options.items())
    text = (f"model: method {m.method}, {len(m.rest)} vertices, {len(m.faces)} triangles, "
            f"{len(m.controls)} controls, {m.n_bones} bones, {m.n_examples} examples; options {opts}")
    d = m.detail_info
    if d is not None:
        text += (f"; details ({d['source']}): {d['levels']} Loop level(s), {d['detailed_vertices']} detailed vertices, "
                 f"{d['bytes_per_vertex']} bytes per detailed vertex")
    return text


def _describe_json(p: Path) -> str:
    try:
        data = json.loads(_text(p, "JSON file"))
    except ValueError as e:
        raise FormatError(f"{p}: not a readable JSON file ({e})") from None
    except RecursionError:
        raise FormatError(f"{p}: not a readable JSON file (nested too deeply)") from None
    try:
        return _describe_json_data(p, data)
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise FormatError(f"{p}: a JSON file with a missing or malformed field ({type(e).__name__}: {e})") from None


def _describe_json_data(p: Path, data) -> str:
    if isinstance(data, dict) and "joints" in data:
        return _describe_skeleton(p)
    if isinstance(data, dict) and data.get("format") == "sparsedeform-markers":
        from .tracks import load_mapping

        m = load_mapping(p)
        return (f"marker mapping: {len(m.controls)} control markers, "
                f"{len(m.alignment)} alignment markers ({', '.join(m.alignment) or 'none'})")
    if isinstance(data, dict) and isinstance(data.get("rms"), dict) and "track_frames" in data:
        return (f"demo report: method {data.get('method')}, {data.get('bones')} bones, "
                f"track of {data['track_frames']} frames, RMS mean {data['rms']['mean']:.4f}, "
                f"max {data['rms']['max']:.4f}")
    if isinstance(data, dict) and "synth_ms" in data and "train_seconds" in data and "vertices" in data:
        return (f"benchmark: method {data.get('method')}, {data['vertices']} vertices, {data.get('bones')} bones, "
                f"training {data['train_seconds']:.2f} s, synthesis {data['synth_ms'].get('total', float('nan')):.2f} ms "
                f"per frame")
    return _describe_skeleton(p)


def _describe_npz(p: Path) -> str:
    # Through the bounded reader: only the arrays named are read, each checked first.
    from .formats import _read_npz, load_track, npz_names

    keys = set(npz_names(p))
    if "tracks" in keys:
        return _track_line(load_track(p))
    if "vertices_high" in keys:
        z = _read_npz(p, required=("vertices", "vertices_high", "faces", "faces_high"))
        v, vh = z["vertices"], z["vertices_high"]
        if v.ndim != 3 or vh.ndim != 3:
            raise FormatError(f"{p}: ground truth vertices must be F × V × 3, got {v.shape} and {vh.shape}")
        return (f"ground truth: {v.shape[0]} frames, {v.shape[1]} vertices "
                f"(high-res {vh.shape[1]}), {len(z['faces'])} / {len(z['faces_high'])} triangles")
    return _describe_examples(p)


def _describe_examples(p: Path) -> str:
    from .formats import load_examples

    ex = load_examples(p)
    lo = ex.vertices[0].min(axis=0)
    hi = ex.vertices[0].max(axis=0)
    ctl = "no controls" if ex.controls is None else f"{len(ex.controls)} controls"
    if ex.labels:
        ctl += f" ({', '.join(ex.labels[:4])}{', ...' if len(ex.labels) > 4 else ''})"
    return (f"example set: {ex.n_frames} frames, {ex.n_vertices} vertices, {ex.n_faces} triangles, {ctl}; "
            f"frame 0 bounding box {np.round(hi - lo, 4).tolist()}")


def _track_line(t) -> str:
    hidden = int((~t.visible).sum())
    labels = "" if not t.labels else f", labels {', '.join(t.labels[:3])}{', ...' if len(t.labels) > 3 else ''}"
    return (f"track: {t.n_frames} frames of {t.n_points} points at {t.fps:g} fps, "
            f"{hidden} missing samples{labels}")


def _describe_skeleton(p: Path) -> str:
    # The core's parser, as Skeleton.load and the viewer use it.
    from . import _core
    from .errors import InputError
    from .formats import read_file_bytes

    try:
        joints, eff, _ = _core.parse_skeleton(read_file_bytes(p, "skeleton file"))
    except (FormatError, InputError) as e:
        raise FormatError(f"{p}: not a sparsedeform skeleton file ({e})") from None
    roots = [name for name, _, parent in joints if parent is None]
    return f"skeleton: {len(joints)} joints, roots {roots}, {len(eff)} end effectors {eff}"
