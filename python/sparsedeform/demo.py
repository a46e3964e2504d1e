"""The main job on the built-in demo hand: generate, train, synthesise a novel track, score it.

:func:`run_demo` writes into one folder::

    hand/          the generated data set (see sparsedeform.hand.generate_hand)
    hand.model     the model trained on hand/examples.npz
    synth.npz      vertices (F, V, 3) synthesised from hand/track.npz, and faces
    report.json    the scores and timings (see run_demo)

Everything but the timings is deterministic for a given seed and resolution.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from .errors import InputError
from .formats import load_examples, load_track
from .geometry import rms_error
from .model import DEFAULT_METHOD, Model
from .report import write_json
from .synthesis import save_frames, synthesize_track

__all__ = ["run_demo", "summary"]


def run_demo(out_dir, *, seed: int = 0, resolution: str = "default", n_track_frames: int = 120,
             method: Optional[str] = None, bones: Optional[int] = None,
             log: Optional[Callable[[str], None]] = None) -> dict:
    """Run the demo job into ``out_dir`` and return its report (also written as report.json).

    The hand's examples and its track share the generator's palm-fixed frame, so the model is
    trained on the examples as they are (``align=False``): a whole-mesh Kabsch alignment of,
    say, the fist to the rest pose would tilt its palm and make the training controls disagree
    with the track's.

    Parameters
    ----------
    out_dir : path
        Output folder (created if missing).
    seed, resolution, n_track_frames
        Passed to :func:`sparsedeform.hand.generate_hand`.
    method, bones
        Passed to :meth:`Model.fit` (default method :data:`DEFAULT_METHOD`, default bones).
    log : callable, optional
        Called with a line of progress per step.

    Returns
    -------
    dict
        ``method``, ``bones``, ``vertices``, ``triangles``, ``controls``, ``examples``,
        ``track_frames``, ``seed``, ``resolution``, ``align``, ``train_seconds``,
        ``synth_ms_per_frame``, ``rms`` (``mean``, ``max`` and ``per_frame``: Table 2 error of
        every track frame against truth.npz, in units of the largest bounding-box side of
        examples frame 0), ``lbs_fit_error`` (``mean``, ``max`` over the non-reference
        examples, or None for the vertex baselines) and ``files``.
    """
    from .hand import generate_hand

    say = log or (lambda line: None)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out} exists and is not a folder")
    method = DEFAULT_METHOD if method is None else method
    hand_dir = out / "hand"

    t0 = time.perf_counter()
    generate_hand(hand_dir, seed=seed, resolution=resolution, n_track_frames=n_track_frames)
    say(f"demo hand generated in {hand_dir} in {time.perf_counter() - t0:.1f} s")

    ex = load_examples(hand_dir / "examples.npz")
    t0 = time.perf_counter()
    model = Model.fit(ex, method=method, bones=bones, align=False)
    train_seconds = time.perf_counter() - t0
    model.save(out / "hand.model")
    say(f"trained {model.method} ({model.n_bones} bones) on {ex.n_frames} examples in {train_seconds:.2f} s")

    track = load_track(hand_dir / "track.npz")
    t0 = time.perf_counter()
    vertices = synthesize_track(model, track, source=str(hand_dir / "track.npz"))
    synth_ms = 1e3 * (time.perf_counter() - t0) / track.n_frames
    save_frames(out / "synth.npz", vertices, model.faces)

    with np.load(hand_dir / "truth.npz", allow_pickle=False) as z:
        truth = z["vertices"].astype(np.float64)
    reference = ex.vertices[0]
    rms = np.array([rms_error(p, t, reference) for p, t in zip(vertices, truth)])
    lbs = model.lbs_errors
    lbs = None if lbs is None or len(lbs) < 2 else np.asarray(lbs[1:])
    report = {
        "method": model.method,
        "bones": model.n_bones,
        "vertices": ex.n_vertices,
        "triangles": ex.n_faces,
        "controls": int(len(model.controls)),
        "examples": ex.n_frames,
        "track_frames": track.n_frames,
        "seed": int(seed),
        "resolution": resolution,
        "align": False,
        "train_seconds": train_seconds,
        "synth_ms_per_frame": synth_ms,
        "rms": {"mean": float(rms.mean()), "max": float(rms.max()), "per_frame": rms.tolist()},
        "lbs_fit_error": None if lbs is None else {"mean": float(lbs.mean()), "max": float(lbs.max())},
        "options": dict(model.options, beta=model.beta),
        "files": {"hand": "hand", "model": "hand.model", "synth": "synth.npz"},
    }
    write_json(out / "report.json", report)
    return report


def summary(report: dict) -> str:
    """A few human-readable lines of a :func:`run_demo` report."""
    lbs = report["lbs_fit_error"]
    lines = [
        f"method {report['method']}, {report['bones']} bones, {report['vertices']} vertices, "
        f"{report['controls']} controls, {report['examples']} examples",
        f"training {report['train_seconds']:.2f} s; synthesis {report['synth_ms_per_frame']:.2f} ms per frame",
        f"track of {report['track_frames']} novel frames: RMS error vs truth mean {report['rms']['mean']:.4f}, "
        f"max {report['rms']['max']:.4f} (units of the rest pose's largest bounding-box side)",
    ]
    if lbs is not None:
        lines.append(f"LBS fitting error of the examples: mean {lbs['mean']:.4f}, max {lbs['max']:.4f}")
    return "\n".join(lines)

