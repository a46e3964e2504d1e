"""The driving acceptance measures (issue 5, §8), written as JSON.

``python -m sparsedeform.drive_eval --hand DIR [--samba PATH] [--horse PATH] -o drive.json``

* **IK on the demo hand** (:func:`ik_eval`): a model trained on ``DIR/examples.npz`` is driven
  by the test track's six end effectors through the skeleton's IK (every method of
  ``IK_METHODS``: the examples' pose prior, DLS from the prior's pose, the paper's plain DLS),
  and by all 20 true controls; the mean vertex error between the two (and each against
  ``truth.npz``) in units of the rest pose's largest bounding-box side, and how closely the IK
  reached its targets.
* **IK on a mesh sequence** (:func:`sequence_ik_eval`, e.g. the horse gallop): trained on
  ``n_train`` evenly spaced frames (aligned to frame 0) with the sequence's controls, driven
  on the other frames from the five controls picked by geometry (:func:`pick_limb_effectors`:
  the four lowest along the up axis as feet, then the highest other one as the head, the
  root) through a suggested skeleton (:func:`sparsedeform.skeleton.suggest_skeleton`), next to
  driving it by all the true controls.
* **Capture robustness** (:func:`capture_eval`): a model trained on every ``stride``-th frame
  of a mesh sequence (samba), aligned to frame 0, is driven by markers at its control
  vertices taken from the raw (unaligned) frames of the whole sequence, through the capture
  pipeline (per-frame rigid alignment from the markers, filling, filtering, lower β). The
  markers get Gaussian noise of ``noise`` × the bounding box per coordinate and 10% of them
  are dropped (visible=false, NaN) at random frames, seeded; the frames are compared with
  those driven by the clean markers.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Optional

import numpy as np

from .animation import CAPTURE_BETA, CaptureSettings
from .formats import Track, load_examples, load_track
from .geometry import align_frames, rms_error
from .model import Model
from .skeleton import IK_METHODS, Skeleton, suggest_skeleton
from .tracks import MarkerMapping

__all__ = ["ik_eval", "sequence_ik_eval", "pick_limb_effectors", "capture_eval", "main"]


def _errors(a: np.ndarray, b: np.ndarray, reference: np.ndarray) -> dict:
    """Per-frame RMS (Table 2) and mean vertex distance of (F, V, 3) frames, over the bbox side."""
    side = float(np.max(np.ptp(reference, axis=0)))
    rms = np.array([rms_error(x, y, reference) for x, y in zip(a, b)])
    mean = np.linalg.norm(a - b, axis=2).mean(axis=1) / side
    return {"mean_vertex": float(mean.mean()), "max_frame_mean_vertex": float(mean.max()),
            "rms_mean": float(rms.mean()), "rms_max": float(rms.max())}


def _ik_methods(model: Model, skeleton: Skeleton, track: Track, truth: np.ndarray, full, reference: np.ndarray) -> dict:
    """Each IK method driven by the track's end-effector columns: errors, reach, internal controls."""
    ee_only = Track(track.positions[:, skeleton.end_effectors], track.visible[:, skeleton.end_effectors], track.fps)
    internal = skeleton.internal_controls
    scale = skeleton.scale
    out = {}
    for method in IK_METHODS:
        t0 = time.perf_counter()
        driven = model.animate(ee_only, ik=skeleton, ik_method=method)
        seconds = time.perf_counter() - t0
        reach = driven.ik_max_error / scale
        ctrl_err = np.linalg.norm(driven.controls[:, internal] - track.positions[:, internal], axis=2) / scale
        out[method] = {
            "ik_vs_all_controls": _errors(driven.vertices, full.vertices, reference),
            "ik_vs_truth": _errors(driven.vertices, truth, reference),
            "end_effector_reach": {
                "unit": "largest side of the rest controls' bounding box",
                "max": float(reach.max()), "mean": float(reach.mean()),
                "frames_within_1e-3": int(np.sum(reach <= 1e-3)),
            },
            "internal_control_error": {"mean": float(ctrl_err.mean()), "max": float(ctrl_err.max())},
            "seconds_ik_and_synthesis": seconds,
        }
    return out


def ik_eval(hand_dir, *, bones: Optional[int] = None, model: Optional[Model] = None) -> dict:
    """IK-driven (six end effectors, every IK method) against 20-control-driven synthesis of
    the hand's test track."""
    hand = Path(hand_dir)
    ex = load_examples(hand / "examples.npz")
    t0 = time.perf_counter()
    if model is None:
        model = Model.fit(ex, bones=bones, align=False)
    train_seconds = time.perf_counter() - t0
    track = load_track(hand / "track.npz")
    skeleton = Skeleton.load(hand / "skeleton.json", model)
    t0 = time.perf_counter()
    full = model.animate(track)
    t1 = time.perf_counter()
    with np.load(hand / "truth.npz", allow_pickle=False) as z:
        truth = z["vertices"].astype(np.float64)
    reference = np.asarray(model.rest)
    methods = _ik_methods(model, skeleton, track, truth, full, reference)
    full_err = _errors(full.vertices, truth, reference)
    return {
        "hand": str(hand),
        "method": model.method,
        "bones": model.n_bones,
        "vertices": int(len(reference)),
        "frames": track.n_frames,
        "end_effectors": skeleton.end_effectors,
        "internal_controls": len(skeleton.internal_controls),
        "train_seconds": train_seconds,
        "all_controls_vs_truth": full_err,
        "ik_methods": methods,
        "acceptance_ratio_prior": methods["prior"]["ik_vs_all_controls"]["mean_vertex"] / full_err["mean_vertex"],
        "seconds": {"synthesis_20_controls": t1 - t0},
    }


def pick_limb_effectors(rest_controls: np.ndarray, *, n_feet: int = 4, up: Optional[int] = None) -> list:
    """End effectors of a standing animal by geometry: the head (root) first, then the feet.

    ``up``: the vertical axis; default the bounding-box axis of middle length (a quadruped is
    longer than it is tall and taller than it is wide; pass ``up`` when that does not hold).
    The feet are the ``n_feet`` controls lowest along it, the head the highest of the others.
    """
    r = np.asarray(rest_controls, dtype=np.float64)
    if up is None:
        up = int(np.argsort(np.ptp(r, axis=0))[1])
    order = np.argsort(r[:, up], kind="stable")
    feet = [int(c) for c in order[:n_feet]]
    others = [int(c) for c in order[n_feet:]]
    if not others:
        raise ValueError(f"{len(r)} controls: need more than {n_feet}")
    head = max(others, key=lambda c: r[c, up])
    return [head] + sorted(feet)


def sequence_ik_eval(sequence, *, n_train: int = 15, bones: Optional[int] = None, metric: str = "geodesic") -> dict:
    """IK on a mesh sequence from five controls picked by geometry (see the module docstring)."""
    ex = load_examples(sequence)
    if ex.controls is None:
        raise ValueError(f"{sequence}: the sequence has no control vertices")
    aligned = align_frames(ex.vertices.astype(np.float64), 0)[0]
    train = np.unique(np.round(np.linspace(0, ex.n_frames - 1, n_train)).astype(int))
    test = np.setdiff1d(np.arange(ex.n_frames), train)
    t0 = time.perf_counter()
    model = Model.fit(aligned[train], ex.faces, ex.controls, bones=bones, align=False)
    train_seconds = time.perf_counter() - t0
    reference = np.asarray(model.rest)
    rest_controls = reference[np.asarray(model.controls)]
    effectors = pick_limb_effectors(rest_controls)
    skeleton = suggest_skeleton(model, effectors, metric=metric)
    k = len(ex.controls)
    track = Track(aligned[test][:, ex.controls], np.ones((len(test), k), dtype=bool), 30.0)
    full = model.animate(track)
    truth = aligned[test]
    methods = _ik_methods(model, skeleton, track, truth, full, reference)
    return {
        "sequence": str(sequence),
        "frames": ex.n_frames,
        "training_frames": train.tolist(),
        "test_frames": len(test),
        "vertices": ex.n_vertices,
        "controls": k,
        "end_effectors": effectors,
        "skeleton_metric": metric,
        "skeleton_parents": [j["parent"] for j in skeleton.joints],
        "method": model.method,
        "bones": model.n_bones,
        "train_seconds": train_seconds,
        "unit": "largest side of frame 0's bounding box",
        "all_controls_vs_truth": _errors(full.vertices, truth, reference),
        "ik_methods": methods,
    }


def capture_eval(sequence, *, stride: int = 12, noise: float = 0.005, drop: float = 0.1, fps: float = 30.0,
                 seed: int = 0, bones: Optional[int] = None) -> dict:
    """Capture robustness on a mesh sequence with suggested controls (see the module docstring)."""
    ex = load_examples(sequence)
    if ex.controls is None:
        raise ValueError(f"{sequence}: the sequence has no control vertices")
    raw = ex.vertices.astype(np.float64)
    aligned = align_frames(raw, 0)[0]
    train = np.arange(0, ex.n_frames, stride)
    t0 = time.perf_counter()
    model = Model.fit(aligned[train], ex.faces, ex.controls, bones=bones, align=False)
    train_seconds = time.perf_counter() - t0
    reference = aligned[0]
    side = float(np.max(np.ptp(reference, axis=0)))
    k = len(ex.controls)
    labels = [f"m{i:02d}" for i in range(k)]
    # No marker of a dancer is rigid: all of them align the capture (Kabsch, least squares).
    mapping = MarkerMapping(labels, labels)
    markers = raw[:, ex.controls]  # the capture is in the raw, unaligned frames
    clean = Track(markers, np.ones((ex.n_frames, k), dtype=bool), fps, labels)
    rng = np.random.default_rng(seed)
    noisy_pos = markers + rng.normal(scale=noise * side, size=markers.shape)
    visible = rng.random((ex.n_frames, k)) >= drop
    noisy = Track(np.where(visible[..., None], noisy_pos, np.nan), visible, fps, labels)
    noise_only = Track(noisy_pos, np.ones((ex.n_frames, k), dtype=bool), fps, labels)
    dropped_only = Track(np.where(visible[..., None], markers, np.nan), visible, fps, labels)

    def run(track: Track, beta: Optional[float], filter_hz: Optional[float]):
        t = time.perf_counter()
        a = model.animate(track, capture=CaptureSettings(beta=beta, mapping=mapping, filter_hz=filter_hz))
        return a, time.perf_counter() - t

    settings = {
        "keyframe_beta3_nofilter": (None, None),
        "capture_beta0.3_nofilter": (CAPTURE_BETA, None),
        "capture_beta0.3_filter8hz": (CAPTURE_BETA, 8.0),
    }
    results = {}
    for name, (beta, hz) in settings.items():
        ref, _ = run(clean, beta, hz)
        cases = {}
        for case, track in (("noise_and_drop", noisy), ("noise_only", noise_only), ("drop_only", dropped_only)):
            a, seconds = run(track, beta, hz)
            nan_frames = int(np.sum(~np.isfinite(a.vertices).all(axis=(1, 2))))
            cases[case] = dict(_errors(a.vertices, ref.vertices, reference), nan_frames=nan_frames,
                               frames_out=a.n_frames, filled_frames=int(a.filled_frames.size), seconds=seconds)
        results[name] = {"beta": model.beta if beta is None else beta, "filter_hz": hz,
                         "vs_clean_same_settings": cases}
        if name == "keyframe_beta3_nofilter":
            clean_keyframe = ref
        else:
            a, _ = run(noisy, beta, hz)
            results[name]["noise_and_drop_vs_clean_keyframe"] = _errors(a.vertices, clean_keyframe.vertices, reference)
    truth_err = _errors(clean_keyframe.vertices, aligned, reference)
    return {
        "sequence": str(sequence),
        "frames": ex.n_frames,
        "vertices": ex.n_vertices,
        "controls": k,
        "training_frames": train.tolist(),
        "method": model.method,
        "bones": model.n_bones,
        "train_seconds": train_seconds,
        "fps_assumed": fps,
        "noise_std_per_coordinate": noise,
        "drop_fraction": drop,
        "dropped_entries": int(np.sum(~visible)),
        "frames_with_drops": int(np.sum(~visible.all(axis=1))),
        "seed": seed,
        "unit": "largest side of frame 0's bounding box",
        "clean_keyframe_vs_aligned_truth": truth_err,
        "settings": results,
    }


def main(argv=None) -> int:
    from .errors import SparseDeformError
    from .report import write_json

    p = argparse.ArgumentParser(prog="python -m sparsedeform.drive_eval", description=__doc__.split("\n\n")[0])
    p.add_argument("--hand", help="demo hand folder (`sparsedeform generate hand --out DIR`)")
    p.add_argument("--samba", help="mesh sequence with controls, e.g. ../shared/data/samba.npz")
    p.add_argument("--horse", help="mesh sequence with controls for IK from five picked effectors, e.g. ../shared/data/horse-gallop.npz")
    p.add_argument("--bones", type=int, help="abstract bones (default: the model's default)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("-o", "--output", required=True, help="JSON report")
    args = p.parse_args(argv)
    if not args.hand and not args.samba and not args.horse:
        p.error("give --hand, --samba and/or --horse")
    report = {}
    try:
        if args.hand:
            report["ik"] = ik_eval(args.hand, bones=args.bones)
            r = report["ik"]
            print(f"hand: 20 controls vs truth: mean vertex error {r['all_controls_vs_truth']['mean_vertex']:.4f} of the bbox")
            for m, x in r["ik_methods"].items():
                print(f"hand: IK {m} (6 end effectors) vs 20 controls: mean vertex error "
                      f"{x['ik_vs_all_controls']['mean_vertex']:.4f}, vs truth {x['ik_vs_truth']['mean_vertex']:.4f}; "
                      f"end effectors within {x['end_effector_reach']['max']:.1e} of the bbox")
        if args.horse:
            report["sequence_ik"] = sequence_ik_eval(args.horse, bones=args.bones)
            r = report["sequence_ik"]
            print(f"sequence: effectors {r['end_effectors']}; all controls vs truth: mean vertex error "
                  f"{r['all_controls_vs_truth']['mean_vertex']:.4f}")
            for m, x in r["ik_methods"].items():
                print(f"sequence: IK {m} vs truth {x['ik_vs_truth']['mean_vertex']:.4f}, vs all controls "
                      f"{x['ik_vs_all_controls']['mean_vertex']:.4f}; reach {x['end_effector_reach']['max']:.1e}")
        if args.samba:
            report["capture"] = capture_eval(args.samba, seed=args.seed, bones=args.bones)
            for name, r in report["capture"]["settings"].items():
                c = r["vs_clean_same_settings"]["noise_and_drop"]
                print(f"capture {name}: noise+drop vs clean RMS {c['rms_mean']:.4f}, NaN frames {c['nan_frames']}, "
                      f"{c['frames_out']} frames out, {c['filled_frames']} filled")
        write_json(args.output, report)
    except SparseDeformError as e:
        print(f"drive_eval: error: {e}", file=sys.stderr)
        return 1
    print(f"written to {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
