"""Side-by-side synthesis benchmark of two builds: this one and another Python environment.

Absolute timings on a shared machine depend on what else runs at that moment, so a speed-up
is only meaningful as a ratio measured in the same run. :func:`run_compare` trains one model
with this build (as :func:`sparsedeform.bench.run_bench` does), saves it, and starts one
worker process per build (this Python and ``other``, e.g. a virtual environment with an
older commit installed). Both load the same model file and time the same novel poses, in
alternating rounds (A B, B A, A B, ...), so that slow phases of the machine hit both alike.
Each round gives every stage's median over the poses; the report gives, per stage, both
builds' medians over the rounds and the median over the rounds of the ratio ``other / this``
(above 1: this build is faster). Both builds' detailed meshes of every pose are compared as
well: ``max_difference_over_bbox`` is the largest coordinate difference over the largest
side of the detailed mesh's bounding box.

The model file must be readable by both builds (the format is versioned; an older build
refuses a newer format with a clear error). Run it as ``sparsedeform bench --compare OTHER``
or ``python -m sparsedeform.bench_compare``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Optional

import numpy as np

from .errors import InputError

__all__ = ["run_compare", "resolve_python"]

#: The worker each build runs: only the public API that every version has (``Model.load``,
#: ``synthesize_timed``, ``synthesize_detailed_timed``), so an old build can run it unchanged.
#: Protocol: one JSON command per line on stdin, one JSON answer per line on stdout.
_WORKER = r"""
import json, sys, time
import numpy as np
import sparsedeform as sd
model = sd.Model.load(sys.argv[1])
poses = np.load(sys.argv[2])
mode = sys.argv[3]
detailed = model.has_details and mode != "-"
def frame(p, kind):
    if kind == "detailed":
        return model.synthesize_detailed_timed(p, mode)
    return model.synthesize_timed(p)
for p in poses[:2]:
    frame(p, "base")
    if detailed:
        frame(p, "detailed")
print(json.dumps({"ready": True, "version": sd.__version__, "file": sd.__file__}), flush=True)
for line in sys.stdin:
    cmd = json.loads(line)
    if cmd["op"] == "time":
        out = []
        for p in poses:
            t0 = time.perf_counter()
            r = frame(p, cmd["kind"])
            wall = time.perf_counter() - t0
            s = dict(r[-1])
            s["wall"] = wall
            out.append(s)
        print(json.dumps({"stages": out}), flush=True)
    elif cmd["op"] == "meshes":
        kind = "detailed" if detailed else "base"
        np.save(cmd["path"], np.stack([np.asarray(frame(p, kind)[-2 if kind == "detailed" else 0]) for p in poses]))
        print(json.dumps({"ok": True}), flush=True)
    else:
        break
"""


def resolve_python(other) -> str:
    """The Python executable of ``other``: an executable, or a virtual environment folder
    (its ``bin/python``). Errors name what is missing."""
    p = Path(other)
    if p.is_dir():
        for cand in (p / "bin" / "python", p / "bin" / "python3", p / "Scripts" / "python.exe"):
            if cand.is_file():
                return str(cand)
        raise InputError(f"{other}: a folder without bin/python (give a virtual environment or a Python executable)")
    if p.is_file() and os.access(p, os.X_OK):
        return str(p)
    raise InputError(f"{other}: not a Python executable or a virtual environment folder")


class _Worker:
    def __init__(self, python: str, model: Path, poses: Path, mode: str, name: str):
        self.name = name
        # Run outside any source tree so that the worker imports its own installed build.
        self.proc = subprocess.Popen([python, "-c", _WORKER, str(model), str(poses), mode], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True, cwd=str(model.parent))
        self.info = self._read()

    def _read(self) -> dict:
        line = self.proc.stdout.readline()
        if not line:
            code = self.proc.wait()
            self.close()
            raise InputError(f"the {self.name} build's benchmark worker failed (exit code {code}); its error is above")
        return json.loads(line)

    def ask(self, **cmd) -> dict:
        self.proc.stdin.write(json.dumps(cmd) + "\n")
        self.proc.stdin.flush()
        return self._read()

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.proc.stdin.write(json.dumps({"op": "quit"}) + "\n")
                self.proc.stdin.close()
            except BrokenPipeError:
                pass
            self.proc.wait(timeout=60)
        for f in (self.proc.stdin, self.proc.stdout):
            try:
                f.close()
            except BrokenPipeError:
                pass


def _same_package(this: dict, other: dict) -> bool:
    """Whether both workers imported the same ``sparsedeform`` package file."""
    try:
        return Path(this["file"]).resolve() == Path(other["file"]).resolve()
    except (KeyError, TypeError, OSError):
        return False


def _same_build_warning(info: dict) -> str:
    return (f"both builds import the same sparsedeform ({info.get('file')}), so this times one build against "
            "itself; the other build's Python inherits this environment, PYTHONPATH included")


def _round_medians(stages: list[dict]) -> dict:
    for s in stages:
        # Builds before the fused detail pass timed its two halves apart.
        if "normals" in s and "displace" in s and "normals_displace" not in s:
            s["normals_displace"] = s.pop("normals") + s.pop("displace")
    names = [k for k in stages[0]]
    out = {k: float(np.median([s[k] for s in stages])) for k in names}
    out["total"] = float(np.median([sum(v for k, v in s.items() if k != "wall") for s in stages]))
    return out


def run_compare(examples, other, controls=None, *, method: Optional[str] = None, bones: Optional[int] = None,
                upsample: int = 0, frames: int = 20, rounds: int = 10, details=None, subdivisions: int = 1,
                detail_mode: str = "predicted", progress=None, model_path=None, **fit_options) -> dict:
    """Trains once with this build and times both builds side by side.

    ``other`` is the other build's Python (an executable or a virtual environment folder);
    ``rounds`` alternating rounds of ``frames`` poses each, for the bones-only frame (``base``)
    and, with ``details``, the detailed frame (``detailed``). The other arguments are those
    of :func:`sparsedeform.bench.run_bench`. ``model_path``: time this saved model instead
    of training one (it must have been trained on these examples with the same ``upsample``
    and, with ``details``, a detail layer).

    Returns a dict with ``this`` and ``other`` (the worker's version and package file),
    per kind (``base``, ``detailed``) the per-stage ms of both builds (``this_ms``,
    ``other_ms``: medians over the rounds of the per-round medians), ``ratio`` (median over
    rounds of ``other / this`` per stage; ``total`` is the sum of the stages, ``wall`` the
    whole call from Python), ``max_difference_over_bbox``, ``same_build`` (both workers imported
    the same package file, e.g. through an inherited ``PYTHONPATH``: the ratios then time one
    build against itself, and ``progress`` and :func:`format_table` say so), and the model and
    machine facts.
    """
    from .bench import interpolated_poses, machine_info, subdivided_examples
    from .details import check_detail_mode, resolve_details
    from .formats import ExampleSet, load_examples
    from .geometry import align_frames
    from .model import DEFAULT_METHOD, Model, resolve_controls

    other_python = resolve_python(other)
    for name, v in (("frames", frames), ("rounds", rounds)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise InputError(f"{name} must be a positive integer, got {v!r}")
    if details is not None:
        check_detail_mode(detail_mode)
        if not (isinstance(details, str) and details == "smooth"):
            raise InputError("the side-by-side benchmark supports details='smooth' only")
    say = progress or (lambda msg: None)
    ex = examples if isinstance(examples, ExampleSet) else load_examples(examples)
    if ex.n_frames < 2:
        raise InputError(f"{ex.source}: the benchmark interpolates between examples and needs at least 2, got {ex.n_frames}")
    idx = resolve_controls(ex, controls)
    ex = subdivided_examples(ex, int(upsample))
    aligned, _ = align_frames(ex.vertices, 0)
    fit = {"details": resolve_details(details, ex.n_frames), "subdivisions": subdivisions} if details is not None else {}
    fit_options = {k: v for k, v in fit_options.items() if v is not None}
    if model_path is not None:
        model, train_seconds = Model.load(model_path), None
        if model.rest.shape[0] != ex.n_vertices or (details is not None and not model.has_details):
            raise InputError(f"{model_path}: the model does not match these examples (upsample {upsample}) and options")
    else:
        say(f"training on {ex.n_vertices} vertices with this build")
        t0 = time.perf_counter()
        model = Model.fit(ExampleSet(aligned, ex.faces), controls=idx, method=method or DEFAULT_METHOD, bones=bones,
                          align=False, **fit, **fit_options)
        train_seconds = time.perf_counter() - t0
    poses = interpolated_poses(aligned[:, idx], int(frames))
    kinds = ["base"] + (["detailed"] if details is not None else [])
    with tempfile.TemporaryDirectory(prefix="sparsedeform-compare-") as tmp:
        tmp = Path(tmp)
        model.save(tmp / "model.sdm")
        np.save(tmp / "poses.npy", poses)
        mode = detail_mode if details is not None else "-"
        workers = []
        try:
            workers.append(_Worker(sys.executable, tmp / "model.sdm", tmp / "poses.npy", mode, "this"))
            workers.append(_Worker(other_python, tmp / "model.sdm", tmp / "poses.npy", mode, "other"))
            same_build = _same_package(workers[0].info, workers[1].info)
            if same_build:
                say(f"warning: {_same_build_warning(workers[0].info)}")
            per_round = {k: {"this": [], "other": []} for k in kinds}
            for r in range(int(rounds)):
                order = workers if r % 2 == 0 else workers[::-1]
                for kind in kinds:
                    for w in order:
                        per_round[kind][w.name].append(_round_medians(w.ask(op="time", kind=kind)["stages"]))
                say(f"round {r + 1}/{rounds}: " + ", ".join(
                    f"{k} {per_round[k]['other'][-1]['total'] / per_round[k]['this'][-1]['total']:.2f}x" for k in kinds))
            meshes = []
            for w in workers:
                w.ask(op="meshes", path=str(tmp / f"{w.name}.npy"))
                meshes.append(np.load(tmp / f"{w.name}.npy"))
        finally:
            for w in workers:
                w.close()
    a, b = meshes
    side = float(np.max(np.ptp(a.reshape(-1, 3), axis=0)))
    result = {
        "this": workers[0].info,
        "other": dict(workers[1].info, python=other_python),
        "method": model.method,
        "examples": ex.source,
        "vertices": ex.n_vertices,
        "triangles": ex.n_faces,
        "bones": model.n_bones,
        "upsample": int(upsample),
        "frames": int(frames),
        "rounds": int(rounds),
        "train_seconds": train_seconds,
        "max_difference_over_bbox": float(np.max(np.abs(a - b)) / side) if a.shape == b.shape else None,
        "same_build": same_build,
        **machine_info(),
    }
    if details is not None:
        info = model.detail_info
        nf = int(info["detailed_vertices"])
        result.update({"details": "smooth", "subdivisions": int(info["levels"]), "detail_mode": detail_mode,
                       "detailed_vertices": nf, "bytes_per_detailed_vertex": int(info["bytes_per_vertex"]),
                       "memory_bytes_per_detailed_vertex": (int(info["bytes_per_vertex"]) * nf + int(info["operator_bytes"])) / nf,
                       "frame_bytes_per_detailed_vertex": int(info["frame_bytes"]) / nf})
    for kind in kinds:
        this, oth = per_round[kind]["this"], per_round[kind]["other"]
        stages = [k for k in this[0] if k in oth[0]]
        result[kind] = {
            "this_ms": {s: 1e3 * float(np.median([x[s] for x in this])) for s in stages},
            "other_ms": {s: 1e3 * float(np.median([x[s] for x in oth])) for s in stages},
            "ratio": {s: float(np.median([o[s] / t[s] if t[s] > 0 else np.nan for o, t in zip(oth, this)])) for s in stages},
            "this_min_ms": {s: 1e3 * float(np.min([x[s] for x in this])) for s in stages},
            "other_min_ms": {s: 1e3 * float(np.min([x[s] for x in oth])) for s in stages},
        }
    return result


def format_table(result: dict) -> str:
    """A Markdown table per kind: stage, other ms, this ms, ratio."""
    lines = [f"warning: {_same_build_warning(result['this'])}", ""] if result.get("same_build") else []
    for kind in ("base", "detailed"):
        if kind not in result:
            continue
        r = result[kind]
        lines.append(f"{kind} frame ({result['detailed_vertices'] if kind == 'detailed' else result['vertices']} vertices), "
                     f"median of {result['rounds']} rounds x {result['frames']} poses")
        lines.append("| stage | other ms | this ms | other / this |")
        lines.append("|---|---|---|---|")
        for s in r["ratio"]:
            lines.append(f"| {s} | {r['other_ms'][s]:.3f} | {r['this_ms'][s]:.3f} | {r['ratio'][s]:.2f} |")
        lines.append("")
    lines.append(f"largest difference of the meshes: {result['max_difference_over_bbox']:.3g} of the bbox")
    return "\n".join(lines)


def main(argv=None) -> None:
    import argparse

    from .report import write_json

    ap = argparse.ArgumentParser(prog="python -m sparsedeform.bench_compare", description=__doc__.split("\n\n")[0])
    ap.add_argument("examples")
    ap.add_argument("--compare", required=True, metavar="OTHER", help="the other build: a virtual environment or its python")
    ap.add_argument("--upsample", type=int, default=0)
    ap.add_argument("--details", choices=["smooth"], default=None)
    ap.add_argument("--subdivisions", type=int, default=1)
    ap.add_argument("--detail-mode", default="predicted")
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--rounds", type=int, default=10)
    ap.add_argument("--model", default=None, metavar="MODEL", help="time this saved model instead of training one")
    ap.add_argument("--json", required=True, metavar="OUT.json")
    args = ap.parse_args(argv)
    result = run_compare(args.examples, args.compare, upsample=args.upsample, details=args.details,
                         subdivisions=args.subdivisions, detail_mode=args.detail_mode, frames=args.frames,
                         rounds=args.rounds, model_path=args.model,
                         progress=lambda m: print(m, file=sys.stderr, flush=True))
    write_json(args.json, result)
    print(format_table(result))
    print(f"written to {args.json}")


if __name__ == "__main__":
    main()
