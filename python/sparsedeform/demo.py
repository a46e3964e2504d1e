"""The main job on the built-in demo hand: generate, train, synthesise a novel track, score it.

:func:`run_demo` writes into one folder::

    hand/          the generated data set (see sparsedeform.hand.generate_hand)
    hand.model     the model trained on hand/examples.npz, with its detail layer (hand/details.npz)
    synth.npz      vertices (F, V, 3) synthesised from hand/track.npz, and faces
    synth_detailed.npz  the detailed meshes (F, V', 3) of the same frames, and their faces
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
        examples, or None for the vertex baselines), ``details`` (the detailed track against
        the high-res truth: ``mean_rms`` and ``mean_normal_angle`` in degrees for every detail
        mode, ``detailed_vertices``, ``bytes_per_vertex``, ``synth_ms_per_frame``) and ``files``.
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
    model = Model.fit(ex, method=method, bones=bones, align=False, details=hand_dir / "details.npz")
    train_seconds = time.perf_counter() - t0
    model.save(out / "hand.model")
    say(f"trained {model.method} ({model.n_bones} bones) and its detail layer "
        f"({model.detail_info['detailed_vertices']} detailed vertices) on {ex.n_frames} examples in {train_seconds:.2f} s")

    track = load_track(hand_dir / "track.npz")
    t0 = time.perf_counter()
    vertices = synthesize_track(model, track, source=str(hand_dir / "track.npz"))
    synth_ms = 1e3 * (time.perf_counter() - t0) / track.n_frames
    save_frames(out / "synth.npz", vertices, model.faces)

    t0 = time.perf_counter()
    detailed = synthesize_track(model, track, source=str(hand_dir / "track.npz"), details=True)
    detailed_ms = 1e3 * (time.perf_counter() - t0) / track.n_frames
    save_frames(out / "synth_detailed.npz", detailed, model.detailed_faces)

    with np.load(hand_dir / "truth.npz", allow_pickle=False) as z:
        truth = z["vertices"].astype(np.float64)
        truth_high = z["vertices_high"].astype(np.float64)
        faces_high = z["faces_high"].astype(np.int64)
    reference = ex.vertices[0]
    rms = np.array([rms_error(p, t, reference) for p, t in zip(vertices, truth)])
    lbs = model.lbs_errors
    lbs = None if lbs is None or len(lbs) < 2 else np.asarray(lbs[1:])
    detail_scores = _score_details(model, track.positions, truth_high, faces_high, reference, detailed)
    detail_scores["synth_ms_per_frame"] = detailed_ms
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
        "details": detail_scores,
        "files": {"hand": "hand", "model": "hand.model", "synth": "synth.npz", "synth_detailed": "synth_detailed.npz"},
    }
    write_json(out / "report.json", report)
    return report


def _score_details(model, controls, truth_high, faces_high, reference, predicted) -> dict:
    """RMS (Table 2 units) and mean normal angle (degrees) of the detailed track against the
    high-res truth, for every detail mode (``predicted`` is ``predicted``)."""
    from .details import DETAIL_MODES, mean_normal_angle

    if truth_high.shape[1] != predicted.shape[1] or not np.array_equal(faces_high, model.detailed_faces):
        raise InputError("the hand's high-res truth does not have the detailed mesh's topology")
    modes = {}
    for mode in DETAIL_MODES:
        frames = predicted if mode == "predicted" else model.synthesize(controls, details=True, mode=mode)
        rms = [rms_error(p, t, reference) for p, t in zip(frames, truth_high)]
        ang = [mean_normal_angle(p, t, faces_high) for p, t in zip(frames, truth_high)]
        modes[mode] = {"mean_rms": float(np.mean(rms)), "mean_normal_angle": float(np.mean(ang))}
    info = model.detail_info
    return {"detailed_vertices": info["detailed_vertices"], "levels": info["levels"],
            "bytes_per_vertex": info["bytes_per_vertex"], "modes": modes}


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
    det = report.get("details")
    if det:
        modes = ", ".join(f"{m} {e['mean_normal_angle']:.2f}°" for m, e in det["modes"].items())
        lines.append(f"detailed track ({det['detailed_vertices']} vertices, {det['synth_ms_per_frame']:.2f} ms per frame): "
                     f"mean normal angle vs the high-res truth: {modes}")
    return "\n".join(lines)

