"""The export acceptance measures (issue 13), written as JSON.

``python -m sparsedeform.export_eval --model hand.model --track track.npz -o export.json [--blender]``

* **Sizes**: for the first 1, 30, 60 and all frames of the track, the ``.glb`` (bones only and
  with details) and the point caches of the same frames as ``sparsedeform synth`` writes
  them (``.npz``, base and detailed), in bytes.
* **Blend-shape approximation** (details): per frame the engine-style rig (blend shapes on
  the rest, then skinning; :meth:`Model.blend_shape_rig`) against ``synthesize_detailed``:
  RMS vertex distance over the largest bounding-box side (Table 2 units) and the mean and
  95th-percentile vertex-normal angle (degrees); and the part of it the cut of the
  subdivided weights to 8 influences adds (the same rig uncut), and the cut to the model's own
  limit (4 by default) instead.
* **Readers** (``--blender``; USD with usd-core installed): the ``.glb`` with details
  imported by Blender and the ``.usd`` skinned by ``UsdSkel.BakeSkinning``, at a few frames,
  against the engine-style rig and against the synthesis.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from .details import normal_angles
from .formats import load_track
from .model import Model
from .report import write_json
from .synthesis import save_frames

__all__ = ["engine_frames", "main"]


def engine_frames(model: Model, controls: np.ndarray, max_influences=None, mode: str = "predicted") -> np.ndarray:
    """(F, V', 3) what an engine draws from the exported detailed rig: blend shapes on the
    rest, then linear blend skinning, with the core's rig frames."""
    rig = model.blend_shape_rig(mode, max_influences)
    frames = model.rig_frames(controls, details=mode)
    ok = rig["bones"] >= 0
    b = np.where(ok, rig["bones"], 0)
    w = np.where(ok, rig["weights"], 0.0)
    out = []
    for f in range(len(controls)):
        shaped = rig["rest"] + np.einsum("s,svi->vi", frames["detail_weights"][f], rig["targets"])
        r, t = frames["rotations"][f], frames["translations"][f]
        moved = np.einsum("vmij,vj->vmi", r[b], shaped) + t[b]
        out.append(np.einsum("vm,vmi->vi", w, moved))
    return np.array(out)


def _rms(a: np.ndarray, b: np.ndarray, side: float) -> float:
    return float(np.sqrt(((a - b) ** 2).sum(axis=-1).mean()) / side)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m sparsedeform.export_eval", description=__doc__.split("\n\n")[0])
    p.add_argument("--model", required=True, help="a bone model with details (e.g. the demo's hand.model)")
    p.add_argument("--track", required=True, help="its track (e.g. hand/track.npz)")
    p.add_argument("-o", "--output", required=True, help="the JSON report")
    p.add_argument("--blender", action="store_true", help="also import the .glb in Blender (on PATH)")
    args = p.parse_args(argv)
    model = Model.load(args.model)
    track = load_track(args.track)
    c = track.positions
    n = len(c)
    report = {"model": str(args.model), "track": str(args.track), "frames": n, "bones": model.n_bones,
              "vertices": len(model.rest), "detailed_vertices": model.detail_info["detailed_vertices"],
              "examples": model.n_examples}

    t0 = time.perf_counter()
    truth = model.synthesize(c, details=True)
    side = float(np.ptp(truth.reshape(-1, 3), axis=0).max())
    from .export import DETAIL_INFLUENCES

    influences = max(DETAIL_INFLUENCES, int(model.options["max_influences"]))
    engine = engine_frames(model, c, max_influences=influences)
    model_limit = engine_frames(model, c, max_influences=int(model.options["max_influences"]))
    uncut = engine_frames(model, c, max_influences=64)
    faces = model.detailed_faces
    angles = np.array([normal_angles(e, t, faces) for e, t in zip(engine, truth)])
    rig = model.blend_shape_rig(max_influences=influences)
    report["approximation"] = {
        "rms_per_frame": [_rms(e, t, side) for e, t in zip(engine, truth)],
        "rms_mean": _rms(engine, truth, side),
        "rms_max": max(_rms(e, t, side) for e, t in zip(engine, truth)),
        "max_distance": float(np.linalg.norm(engine - truth, axis=-1).max() / side),
        "normal_angle_mean_deg": float(angles.mean()),
        "normal_angle_p95_deg": float(np.percentile(angles, 95)),
        "uncut_rms_mean": _rms(uncut, truth, side),
        "cut_vs_uncut_rms_mean": _rms(engine, uncut, side),
        "model_limit": int(model.options["max_influences"]),
        "model_limit_rms_mean": _rms(model_limit, truth, side),
        "model_limit_max_distance": float(np.linalg.norm(model_limit - truth, axis=-1).max() / side),
        "max_influences": int(rig["bones"].shape[1]),
        "max_cut_weight": float(rig["max_cut_weight"]),
        "seconds": time.perf_counter() - t0,
    }
    # For scale: the detail itself (the synthesis with and without displacements).
    plain = model.synthesize(c, details=True, mode="none")
    report["approximation"]["detail_rms_mean"] = _rms(plain, truth, side)

    base = model.synthesize(c)
    sizes = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for k in sorted({1, min(30, n), min(60, n), n}):
            sub = track.__class__(c[:k], track.visible[:k], track.fps, list(track.labels))
            row = {"frames": k}
            row["glb_details"] = model.export(tmp / "d.glb", sub).bytes
            row["glb_bones"] = model.export(tmp / "b.glb", sub, details=False).bytes
            save_frames(tmp / "synth_detailed.npz", truth[:k], faces)
            save_frames(tmp / "synth.npz", base[:k], model.faces)
            row["cache_detailed_npz"] = (tmp / "synth_detailed.npz").stat().st_size
            row["cache_base_npz"] = (tmp / "synth.npz").stat().st_size
            try:
                row["usd_details"] = model.export(tmp / "d.usd", sub).bytes
            except Exception as e:  # usd-core missing
                row["usd_details"] = f"not written: {e}"
            row["ratio_cache_detailed_over_glb_details"] = row["cache_detailed_npz"] / row["glb_details"]
            sizes.append(row)
        report["sizes"] = sizes

        picks = sorted({0, n // 4, n // 2, (3 * n) // 4, n - 1})
        readers = {}
        glb = tmp / "hand.glb"
        model.export(glb, track, fps=track.fps)
        if args.blender:
            from .blender_check import run_blender

            out = tmp / "blender.npz"
            t1 = time.perf_counter()
            run_blender(glb, out, track.fps, picks, timeout=600)
            with np.load(out) as d:
                got = d["vertices"]
            readers["blender"] = {
                "frames": picks,
                "max_vs_engine": float(max(np.abs(g - engine[f]).max() for g, f in zip(got, picks)) / side),
                "rms_vs_synthesis": [_rms(g, truth[f], side) for g, f in zip(got, picks)],
                "seconds": time.perf_counter() - t1,
            }
        try:
            from pxr import Gf, Usd, UsdGeom, UsdSkel

            usd = tmp / "hand.usd"
            model.export(usd, track)
            stage = Usd.Stage.Open(str(usd))
            UsdSkel.BakeSkinning(UsdSkel.Root(stage.GetPrimAtPath("/Rig")), Gf.Interval(0, n - 1))
            pts = UsdGeom.Mesh(stage.GetPrimAtPath("/Rig/Mesh")).GetPointsAttr()
            got = [np.asarray(pts.Get(float(f)), dtype=np.float64) for f in picks]
            readers["usd_core"] = {
                "frames": picks,
                "max_vs_engine": float(max(np.abs(g - engine[f]).max() for g, f in zip(got, picks)) / side),
                "rms_vs_synthesis": [_rms(g, truth[f], side) for g, f in zip(got, picks)],
            }
        except ImportError:
            pass
        report["readers"] = readers
    write_json(args.output, report)
    a = report["approximation"]
    print(f"engine-style rig vs synthesis: RMS {a['rms_mean']:.2e} (max frame {a['rms_max']:.2e}) of the bbox, "
          f"normal angle mean {a['normal_angle_mean_deg']:.2f} deg; cut adds {a['cut_vs_uncut_rms_mean']:.2e}; "
          f"{n}-frame .glb {sizes[-1]['glb_details'] / 1e6:.2f} MB vs point cache {sizes[-1]['cache_detailed_npz'] / 1e6:.1f} MB",
          file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
