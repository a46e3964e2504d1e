"""The ``sparsedeform`` command line.

Every command validates its input and fails with a one-line message naming the problem and
a non-zero exit code, never a traceback; outputs are written atomically, and an output that
is one of the command's inputs is refused. An unexpected failure (a bug) prints one line
asking for a report; ``--debug`` adds the traceback.
"""

from __future__ import annotations

import argparse
import math
import os
import re
import sys
import time
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from .errors import InputError, SparseDeformError

EXIT_ERROR = 1
EXIT_USAGE = 2
EXIT_BUG = 3
EXIT_INTERRUPTED = 130


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of the ``sparsedeform`` command; returns the exit code.

    Expected failures (bad input, unreadable files, a full disk, running out of memory) print
    one line ``sparsedeform: error: ...`` and return 1; bad arguments return 2; Ctrl-C returns
    130; anything else is a bug: one line asking for a report (the traceback with ``--debug``)
    and 3.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv  # accepted anywhere on the line
    argv = [a for a in argv if a != "--debug"]
    try:
        return _main(argv)
    except KeyboardInterrupt:
        print("sparsedeform: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as e:  # noqa: BLE001 - the one place that turns a bug into a report
        if debug:
            import traceback

            traceback.print_exc()
        where = "" if debug else "; rerun with --debug for the traceback"
        print(f"sparsedeform: internal error: {type(e).__name__}: {_one_line(e)} (please report this, with the "
              f"command line{where})", file=sys.stderr)
        return EXIT_BUG


def _main(argv: list[str]) -> int:
    parser = _parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # a usage error (one line, see _Parser.error), --help or --version
        return e.code if isinstance(e.code, int) else EXIT_USAGE
    if not hasattr(args, "run"):
        parser.print_help(sys.stderr)
        return EXIT_USAGE
    try:
        _refuse_clobber(args)
        args.run(args)
    except SparseDeformError as e:
        print(f"sparsedeform: error: {_one_line(e)}", file=sys.stderr)
        return EXIT_ERROR
    except OSError as e:
        print(f"sparsedeform: error: {e.strerror or e}: {e.filename or ''}".rstrip(": "), file=sys.stderr)
        return EXIT_ERROR
    except MemoryError:
        print("sparsedeform: error: out of memory (the input asks for more memory than this machine has)",
              file=sys.stderr)
        return EXIT_ERROR
    except RecursionError:
        print("sparsedeform: error: the input is nested too deeply to read", file=sys.stderr)
        return EXIT_ERROR
    return 0


def _one_line(e: BaseException) -> str:
    """The message of ``e`` on one line (long ones shortened)."""
    text = " ".join(str(e).split()) or type(e).__name__
    return text if len(text) <= 2000 else text[:2000] + " ..."


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors: ``sparsedeform train: error: ... (see --help)``."""

    def error(self, message: str):  # type: ignore[override]
        print(f"{self.prog}: error: {_one_line(message)} (see {self.prog} --help)", file=sys.stderr)
        raise SystemExit(EXIT_USAGE)


# ----------------------------------------------------------------------------- argument types
# Validated at the boundary: argparse reports a bad value as a usage error naming the option.


def _integer(low: int, high: Optional[int] = None):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if value < low or (high is not None and value > high):
            bound = f"at least {low}" if high is None else f"in {low}..{high}"
            raise argparse.ArgumentTypeError(f"{value} is out of range (must be {bound})")
        return value

    parse.__name__ = "integer"
    return parse


def _number(low: float, high: float = math.inf, *, low_open: bool = False):
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not math.isfinite(value) or value < low or (low_open and value == low) or value > high:
            bound = f"{'>' if low_open else '>='} {low:g}" + ("" if high == math.inf else f" and <= {high:g}")
            raise argparse.ArgumentTypeError(f"{text} is out of range (must be finite, {bound})")
        return value

    parse.__name__ = "number"
    return parse


def _fit_option(text: str) -> tuple[str, object]:
    """``register --option KEY=VALUE``: :func:`sparsedeform.registration.parse_fit_option`."""
    from .registration import parse_fit_option

    try:
        return parse_fit_option(text)
    except InputError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _stiffness(text: str) -> list[float]:
    """A comma-separated schedule of finite positive numbers, non-increasing."""
    try:
        values = [float(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected comma-separated numbers") from None
    if not all(math.isfinite(v) and v > 0 for v in values):
        raise argparse.ArgumentTypeError(f"{text!r}: every stiffness must be finite and > 0")
    if any(b > a for a, b in zip(values, values[1:])):
        raise argparse.ArgumentTypeError(f"{text!r}: the schedule must be non-increasing (e.g. 10,3,1)")
    return values


# Input and output arguments of each command (attribute names), for _refuse_clobber.
_IO = {
    "train": (("examples", "controls", "details"), ("output",)),
    "synth": (("model", "track"), ("output",)),
    "animate": (("model", "track", "ik", "markers"), ("output",)),
    "crossval": (("examples", "controls", "details"), ("out", "json")),
    "bench": (("examples", "controls", "details"), ("json",)),
    "suggest": (("examples",), ("output",)),
    "align": (("examples", "points"), ("output",)),
    "register": (("template", "scans", "markers"), ("output", "json")),
    "skeleton_suggest": (("examples", "controls"), ("output",)),
    "export": (("model", "track", "ik", "markers"), ("output",)),
}


def _refuse_clobber(args: argparse.Namespace) -> None:
    """InputError when an output of the command resolves to one of its inputs.

    Compares resolved paths and, for files that exist, the files themselves (hard links);
    an OBJ/PLY frames output ``OUT.obj`` also covers its per-frame files ``OUT_0000.obj``.
    """
    inputs_names, output_names = _IO.get(getattr(args, "command_name", ""), ((), ()))
    inputs: list[tuple[str, Path]] = []
    for name in inputs_names:
        value = getattr(args, name, None)
        for v in value if isinstance(value, list) else [value]:
            if isinstance(v, str) and v and os.path.exists(v):
                inputs.append((name, Path(v)))
    for name in output_names:
        out = getattr(args, name, None)
        if not isinstance(out, str) or not out:
            continue
        target = Path(out)
        frames = re.compile(re.escape(target.stem) + r"_[0-9]{4,}" + re.escape(target.suffix) + "$")
        for in_name, source in inputs:
            if _same_file(source, target) or (
                    source.resolve().parent == target.resolve().parent and frames.match(source.name)):
                raise InputError(f"the output {out} would overwrite the input {source} ({in_name}); "
                                 "write the output elsewhere")


def _same_file(a: Path, b: Path) -> bool:
    if a.resolve() == b.resolve():
        return True
    try:
        return b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def _parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="sparsedeform",
        description="Detail-preserving controllable deformation from sparse examples.",
    )
    from . import __version__

    p.add_argument("--version", action="version", version=f"sparsedeform {__version__}")
    p.add_argument("--debug", action="store_true", help="print the traceback of an unexpected error")
    sub = p.add_subparsers(title="commands", metavar="COMMAND")

    demo = sub.add_parser("demo", help="run the main job on the built-in demo hand",
                          description="Generate the demo hand into DIR/hand, train the default method on its "
                                      "examples (DIR/hand.model), synthesise its novel test track (DIR/synth.npz) "
                                      "and score it against the ground truth (DIR/report.json).")
    demo.add_argument("--out", default="sparsedeform-demo", help="output folder (default: %(default)s)")
    demo.add_argument("--seed", type=_integer(0), default=0)
    demo.add_argument("--resolution", choices=["default", "small"], default="default")
    demo.set_defaults(run=_demo)

    train = sub.add_parser("train", help="train a deformation model from example poses")
    train.add_argument("examples", help="example set (.npz, mesh folder or mesh file)")
    _add_fit_options(train)
    train.add_argument("--kc", type=_integer(1), default=7, help="control points per bone, §6.1.1 (default: %(default)s)")
    train.add_argument("--kp", type=_integer(1), default=7, help="neighbouring poses per local model, §6.1.2 (default: %(default)s)")
    train.add_argument("--max-influences", type=_integer(1, 8), default=4, help="skinning influences per vertex, 1..8 (default: %(default)s)")
    train.add_argument("--no-align", action="store_true",
                       help="train on the examples as they are (already registered), without rigid alignment to frame 0")
    _add_detail_options(train)
    train.add_argument("-o", "--output", required=True, help="model file to write (e.g. hand.model)")
    train.set_defaults(run=_train, command_name="train")

    synth = sub.add_parser("synth", help="synthesise the poses of a control-point track")
    synth.add_argument("model", help="model file written by `train`")
    synth.add_argument("track", help="control-point track (.npz or .csv), in the model's rest frame")
    synth.add_argument("-o", "--output", required=True,
                       help="OUT.npz (all frames), or OUT.obj/.ply (one frame; several: OUT_0000.obj, ...)")
    synth.add_argument("--detail-mode", metavar="MODE",
                       help="for a model trained with details: predicted (default), static, cascaded or none "
                            "(the detail layer is part of the model, so --details and --subdivisions are train options)")
    synth.add_argument("--no-details", action="store_true",
                       help="write the low-res base even when the model has details (the fast preview)")
    synth.set_defaults(run=_synth, command_name="synth")

    anim = sub.add_parser("animate", help="drive a model by a keyframed, captured (C3D) or end-effector track",
                          description="Synthesise mesh frames from a track (.npz, .csv or .c3d): keyframes as they are, "
                                      "motion capture with --mode capture (lower beta, rigid alignment and label mapping "
                                      "with --markers, filling of invisible markers, zero-phase filtering), or only the "
                                      "end effectors with --ik (damped-least-squares IK gives the other controls).")
    anim.add_argument("model", help="model file written by `train`")
    anim.add_argument("track", help="track (.npz, .csv or .c3d)")
    anim.add_argument("-o", "--output", required=True,
                      help="OUT.npz (vertices F x V x 3), OUT.obj/.ply (one file per frame) or OUT.usd/.usda/.usdc")
    anim.add_argument("--ik", metavar="SKELETON", help="skeleton file (skeleton.json): read only the end effectors, solve the rest")
    anim.add_argument("--ik-method", choices=["prior", "prior_start", "dls"],
                      help="with --ik: prior (the examples' pose prior places the internal controls; the default), "
                           "prior_start (damped least squares from the prior's pose) or dls (the paper's plain IK)")
    anim.add_argument("--damping", type=_number(0.0, low_open=True), default=0.02,
                      help="with --ik: the damped-least-squares damping, a fraction of the skeleton's size "
                           "(default: %(default)s)")
    anim.add_argument("--mode", choices=["keyframe", "capture"], default="keyframe",
                      help="keyframe: the model's beta, every point visible; capture: beta 0.3, filling, filtering "
                           "(default: %(default)s)")
    anim.add_argument("--markers", metavar="MAPPING", help="marker mapping (JSON: labels to controls, alignment markers); capture mode")
    anim.add_argument("--format", choices=["npz", "obj", "ply", "usd"], help="output format (default: by the extension)")
    anim.add_argument("--beta", type=_number(0.0), help="capture mode: the Poisson control weight (default: 0.3)")
    anim.add_argument("--filter-hz", type=_number(0.0), default=8.0,
                      help="capture mode: zero-phase low-pass cut-off in Hz, 0 for none (default: %(default)s)")
    anim.add_argument("--fps", type=_number(0.0, 10000.0, low_open=True),
                      help="resample the track to this rate first (cubic; e.g. a 120 Hz capture to 30; default: as it is)")
    anim.add_argument("--c3d-scale", type=_number(0.0, low_open=True), default=1.0,
                      help="multiply C3D coordinates by this (0.001: millimetres to metres; default: %(default)s)")
    anim.set_defaults(run=_animate, command_name="animate")

    ex = sub.add_parser("export", help="write the model as a skinned rig: glTF 2.0 (.glb/.gltf) or USD (UsdSkel)",
                        description="Write a bone model as what engines and DCCs run: a skinned mesh (one joint per "
                                    "abstract bone under one root), the detail layer as blend shapes (morph targets, "
                                    "one per training example, applied before skinning) and, with a track, an "
                                    "animation (joint rotations and translations, blend-shape weights per frame). "
                                    "Without a track: the rest pose and the rig. Engines handle far fewer joints than "
                                    "the default model's (up to 1,500): train with `train --bones N` (e.g. 100) for "
                                    "engines; above 256 joints a glTF export warns. --bake writes the time-sampled "
                                    "point cache (USD) instead of a rig.")
    ex.add_argument("model", help="model file written by `train` (a bone method)")
    ex.add_argument("track", nargs="?", help="track (.npz, .csv or .c3d) to animate; without it the rest pose only")
    ex.add_argument("-o", "--output", required=True, help="OUT.glb, OUT.gltf (one file, buffer embedded), OUT.usd, .usda or .usdc")
    ex.add_argument("--details", choices=["on", "off"],
                    help="the detail layer as blend shapes (default: on when the model has one)")
    ex.add_argument("--detail-mode", default="predicted", choices=["predicted", "static", "cascaded"],
                    help="whose displacements the blend shapes are (default: %(default)s)")
    ex.add_argument("--influences", type=_integer(1, 16), metavar="N",
                    help="with details: skinning influences per detailed vertex, 1..16 (default: 8, or the model's "
                         "limit if higher; the subdivided weights have up to ~20, and cutting them to 4 costs accuracy)")
    ex.add_argument("--fps", type=_number(0.0, 10000.0, low_open=True),
                    help="resample the track to this rate first (cubic, as in `animate`; default: the track's rate)")
    ex.add_argument("--mode", choices=["keyframe", "capture"], default="keyframe",
                    help="how the track drives the model, as in `animate` (default: %(default)s)")
    ex.add_argument("--ik", metavar="SKELETON", help="skeleton file: the track's end effectors drive the controls by IK")
    ex.add_argument("--ik-method", choices=["prior", "prior_start", "dls"],
                    help="with --ik: as in `animate` (default: the pose prior learned from the model's examples)")
    ex.add_argument("--markers", metavar="MAPPING", help="marker mapping (JSON), capture mode")
    ex.add_argument("--beta", type=_number(0.0), help="capture mode: the Poisson control weight (default: 0.3)")
    ex.add_argument("--bake", action="store_true",
                    help="write the synthesised frames as a time-sampled USD point cache instead of a rig (needs a track)")
    ex.set_defaults(run=_export, command_name="export")

    cv = sub.add_parser("crossval", help="leave-one-out or held-out-frame evaluation (Table 2 error)")
    cv.add_argument("examples", help="example set (.npz, mesh folder or mesh file)")
    _add_fit_options(cv, all_methods=True)
    cv.add_argument("--train-frames", metavar="LIST",
                    help="comma-separated frames to train on once (e.g. 0,12,24); the others are predicted "
                         "(default: leave-one-out over every frame)")
    cv.add_argument("--out", required=True, metavar="PRED.npz",
                    help="predictions: frames, vertices (in the input's own frame), faces")
    cv.add_argument("--json", required=True, metavar="REPORT.json", help="the report")
    _add_detail_options(cv, mode=True)
    cv.set_defaults(run=_crossval, command_name="crossval")

    bench = sub.add_parser("bench", help="time training and the synthesis stages on novel poses")
    bench.add_argument("examples", help="example set (.npz, mesh folder or mesh file)")
    _add_fit_options(bench, beta=False)
    bench.add_argument("--upsample", type=_integer(0, 4), default=0,
                       help="Loop-subdivide every example this many times first, to reach a larger scale, 0..4 "
                            "(default: %(default)s)")
    _add_detail_options(bench, mode=True)
    bench.add_argument("--frames", type=_integer(1), default=50, help="novel poses to time (default: %(default)s)")
    bench.add_argument("--json", required=True, metavar="OUT.json", help="the benchmark report")
    bench.add_argument("--compare", metavar="OTHER", default=None,
                       help="time another build side by side: its virtual environment or Python executable "
                            "(e.g. an older commit installed there); reports per-stage ratios (sparsedeform.bench_compare)")
    bench.add_argument("--rounds", type=_integer(1), default=10,
                       help="with --compare: alternating rounds of --frames poses per build (default: %(default)s)")
    bench.set_defaults(run=_bench, command_name="bench")

    gen = sub.add_parser("generate", help="generate built-in data sets")
    gsub = gen.add_subparsers(title="data sets", metavar="DATASET")
    hand = gsub.add_parser("hand", help="the procedural demo hand (examples, details, skeleton, track, truth)")
    hand.add_argument("--out", required=True, help="output folder")
    hand.add_argument("--seed", type=_integer(0), default=0)
    hand.add_argument("--resolution", choices=["default", "small"], default="default")
    hand.add_argument("--frames", type=_integer(2, 1_000_000), default=120, help="test-track frames (default: %(default)s)")
    hand.add_argument("--subdivisions", type=int, choices=[1, 2], default=1,
                      help="Loop levels of the high-res mesh (default: %(default)s)")
    hand.set_defaults(run=_generate_hand)

    info = sub.add_parser("info", help="describe a model, data file, example folder or demo folder")
    info.add_argument("path")
    info.set_defaults(run=_info)

    ctl = sub.add_parser("controls", help="control-point tools")
    csub = ctl.add_subparsers(title="actions", metavar="ACTION")
    sug = csub.add_parser("suggest", help="suggest control vertices by geodesic farthest-point sampling")
    sug.add_argument("examples", help="example set (.npz, mesh folder or mesh file)")
    sug.add_argument("-n", type=_integer(1), default=16, help="number of control points (default: %(default)s)")
    sug.add_argument("--frame", type=_integer(0), default=0, help="frame to sample on (default: %(default)s)")
    sug.add_argument("-o", "--output", help="write the indices to this text file (default: print)")
    sug.set_defaults(run=_controls_suggest, command_name="suggest")

    skel = sub.add_parser("skeleton", help="skeleton tools (IK)")
    ssub = skel.add_subparsers(title="actions", metavar="ACTION")
    ssug = ssub.add_parser("suggest", help="build a skeleton file over a model's controls for IK",
                           description="A ball-joint tree over the control points (minimum spanning tree by edge-path "
                                       "or straight-line distance), rooted at the first end effector.")
    ssug.add_argument("examples", help="example set with control points (.npz, mesh folder), or a model file")
    ssug.add_argument("--end-effectors", required=True, metavar="I,J,...",
                      help="control indices (0-based, in the controls' order) the user drives; the first is the root")
    ssug.add_argument("--metric", choices=["geodesic", "euclidean"], default="geodesic",
                      help="distance between controls (default: %(default)s: edge paths on the mesh)")
    ssug.add_argument("--controls", metavar="FILE", help="control vertex indices (default: the example set's)")
    ssug.add_argument("--frame", type=_integer(0), default=0, help="frame whose mesh gives the distances (default: %(default)s)")
    ssug.add_argument("-o", "--output", required=True, help="skeleton file to write (skeleton.json)")
    ssug.set_defaults(run=_skeleton_suggest, command_name="skeleton_suggest")

    al = sub.add_parser("align", help="rigidly align every example to a reference frame")
    al.add_argument("examples")
    al.add_argument("--reference", type=_integer(0), default=0, help="reference frame (default: %(default)s)")
    al.add_argument("--points", help="control-point file of corresponding vertices to align on (default: all)")
    al.add_argument("-o", "--output", required=True, help="aligned example set (.npz)")
    al.set_defaults(run=_align, command_name="align")

    view = sub.add_parser("view", help="open a model (and a track) in the native viewer, sparsedeform-viewer")
    view.add_argument("model")
    view.add_argument("track", nargs="?", help="control-point track (.npz or .csv)")
    view.add_argument("--ik", metavar="SKELETON", help="skeleton.json: start in IK end-effector mode")
    view.add_argument("--synthesis", choices=["auto", "gpu", "cpu"],
                      help="where the viewer synthesises the mesh: on a GPU's compute shaders, uploading only the "
                           "frame's rig state, or the CPU (default auto: the GPU on a real GPU, else the CPU)")
    view.set_defaults(run=_view)
    rg = sub.add_parser("register", help="register raw scans of any topology to a template (§5)",
                        description="Rigidly align every scan to the template from its markers, fit the template "
                                    "onto it, and write the registered same-topology example set.")
    rg.add_argument("template", help="template mesh (.obj/.ply); marker files index its vertices")
    rg.add_argument("scans", nargs="*", help="scan meshes (.obj/.ply), any topology")
    rg.add_argument("--markers", metavar="DIR",
                    help="folder of marker files SCAN_STEM.csv, lines template_vertex,x,y,z (required with scans)")
    rg.add_argument("-o", "--output", help="registered example set to write (.npz; required with scans)")
    rg.add_argument("--suggest-markers", type=_integer(1), metavar="N",
                    help="print N template vertices spread by geodesic farthest points (extremities first) with "
                         "their coordinates, as template_vertex,x,y,z lines, and exit: where to place the markers")
    rg.add_argument("--json", help="fitting errors report (default: OUTPUT with .json)")
    rg.add_argument("--details", metavar="DIR", help="also write the scans, moved into the template's frame, "
                                                     "as DIR/NAME.ply (the detail meshes)")
    rg.add_argument("--retile", type=_integer(4), metavar="N", help="retile the template to about N vertices and smooth it")
    rg.add_argument("--no-template", action="store_true", help="do not make the template pose the first example")
    rg.add_argument("--scale", action="store_true", help="estimate a uniform scale in the rigid alignment")
    rg.add_argument("--stiffness", type=_stiffness, help="comma-separated stiffness schedule, non-increasing; a value repeated "
                                        "runs more iterations at it (default: the core's, 10,10,10,3,3,3,1,1,1,0.3,0.1,0.03)")
    rg.add_argument("--option", type=_fit_option, action="append", default=[], metavar="KEY=VALUE",
                    help="any fitting option of sparsedeform.register (repeatable), e.g. point_to_plane=0, "
                         "start_shape=false, graph_nodes=0; the earlier, faster fit: --stiffness 10,3,1,0.3,0.1,0.03 "
                         "--option point_to_plane=0 --option start_shape=false")
    rg.set_defaults(run=_register, command_name="register")
    return p


def _add_fit_options(p: argparse.ArgumentParser, *, all_methods: bool = False, beta: bool = True) -> None:
    from .model import DEFAULT_METHOD, METHODS

    p.add_argument("--controls", metavar="FILE", help="control-point file (default: the example set's controls)")
    extra = "; 'all' runs every method" if all_methods else ""
    p.add_argument("--method", default=DEFAULT_METHOD,
                   help=f"one of {', '.join(METHODS)}{extra} (default: %(default)s)")
    p.add_argument("--bones", type=_integer(1), help="abstract bone count (default: triangles / 40, clamped to 50..1500)")
    if beta:
        p.add_argument("--beta", type=_number(0.0, low_open=True), default=3.0,
                       help="weight of the control term of the Poisson solve (default: %(default)s)")


def _add_detail_options(p: argparse.ArgumentParser, *, mode: bool = False) -> None:
    """The fine-scale layer's options (§5, §6.2)."""
    p.add_argument("--details", metavar="PATH|smooth",
                   help="train the detail layer: high-res example meshes (one per example, e.g. hand/details.npz) "
                        "or 'smooth' (the detail the examples carry themselves, over Taubin-smoothed bases)")
    p.add_argument("--subdivisions", type=_integer(0, 2), default=1,
                   help="Loop levels of the detailed mesh over the base, 0..2 (default: %(default)s)")
    p.add_argument("--smoothing", type=_integer(0), default=10,
                   help="Taubin iterations of --details smooth, the smoothing strength (default: %(default)s)")
    if mode:
        p.add_argument("--detail-mode", default="predicted",
                       help="predicted (the paper), static (reference-pose map), cascaded (from the predicted bones) "
                            "or none (default: %(default)s)")


def _detail_fit(args: argparse.Namespace) -> dict:
    """Model.fit keywords for the detail options (empty without --details)."""
    if args.details is None:
        return {}
    if getattr(args, "detail_mode", None) is not None:
        from .details import check_detail_mode

        check_detail_mode(args.detail_mode)
    details = "smooth" if args.details == "smooth" else args.details
    if details != "smooth" and not Path(details).exists():
        raise InputError(f"--details {details}: no such file or folder (give a high-res example set or 'smooth')")
    return {"details": details, "subdivisions": args.subdivisions, "smoothing": args.smoothing}


def _load_examples_and_controls(args: argparse.Namespace):
    from .formats import load_controls, load_examples

    ex = load_examples(args.examples)
    if args.controls:
        idx = load_controls(args.controls, ex.n_vertices)[0]
    elif ex.controls is None:
        raise InputError(f"{args.examples}: the example set has no control points; give --controls FILE")
    else:
        idx = ex.controls
    return ex, idx


def _check_output(path: str, option: str, suffixes: Optional[Sequence[str]] = None) -> Path:
    """Fail before any work on an output that cannot be written."""
    target = Path(path)
    if suffixes is not None and target.suffix.lower() not in suffixes:
        raise InputError(f"{option} {target}: expected a {' or '.join(suffixes)} file")
    if target.is_dir():
        raise InputError(f"{option} {target} is a folder")
    if not target.parent.is_dir():
        raise InputError(f"{option} {target}: folder {target.parent} does not exist")
    return target


def _demo(args: argparse.Namespace) -> None:
    from .demo import run_demo, summary

    out = Path(args.out)
    report = run_demo(out, seed=args.seed, resolution=args.resolution, log=print)
    print(summary(report))
    print(f"written to {out}: hand/, hand.model, synth.npz, synth_detailed.npz, report.json")
    from .viewer import render_preview

    print(render_preview(out / "hand.model", out / "hand" / "track.npz", out / "preview.png",
                         frame=report["track_frames"] // 2))


def _train(args: argparse.Namespace) -> None:
    from .model import Model

    out = _check_output(args.output, "-o")
    ex, idx = _load_examples_and_controls(args)
    detail = _detail_fit(args)
    t0 = time.perf_counter()
    model = Model.fit(ex, controls=idx, method=args.method, bones=args.bones, kc=args.kc, kp=args.kp,
                      beta=args.beta, max_influences=args.max_influences, align=not args.no_align, **detail)
    seconds = time.perf_counter() - t0
    model.save(out)
    print(f"trained {model.method} on {ex.n_frames} examples in {seconds:.2f} s: {ex.n_vertices} vertices, "
          f"{model.n_bones} bones, {len(idx)} controls")
    if model.has_details:
        print(_detail_summary(model.detail_info))
    lbs = model.lbs_errors
    if lbs is not None and len(lbs) > 1:
        print(f"LBS fitting error (Table 2 units, {len(lbs) - 1} non-reference examples): "
              f"mean {float(lbs[1:].mean()):.5f}, max {float(lbs[1:].max()):.5f}")
    print(f"model written to {out}")


def _detail_summary(info: dict) -> str:
    source = "smooth" if info["source"] == "smooth" else "high-res meshes"
    how = f"{info['direct']} examples by direct difference"
    if info["rays"]:
        how += f", {info['rays']} rays ({info['fallbacks']} nearest-point fallbacks)"
    return (f"details ({source}): {info['levels']} Loop level(s), {info['detailed_vertices']} detailed vertices, "
            f"{info['bytes_per_vertex']} bytes per detailed vertex; {how}")


def _synth(args: argparse.Namespace) -> None:
    from .formats import load_track
    from .model import Model
    from .synthesis import check_frames_path, save_frames, synthesize_track

    out = check_frames_path(args.output)
    model = Model.load(args.model)
    detailed = model.has_details and not args.no_details
    if args.detail_mode is not None:
        from .details import check_detail_mode

        check_detail_mode(args.detail_mode)
        if not model.has_details:
            raise InputError(f"--detail-mode: {args.model} has no detail layer (train it with --details)")
        if args.no_details:
            raise InputError("--detail-mode and --no-details contradict each other")
    track = load_track(args.track)
    t0 = time.perf_counter()
    vertices = synthesize_track(model, track, source=str(args.track), details=detailed,
                                mode=args.detail_mode or "predicted")
    faces = model.detailed_faces if detailed else model.faces
    seconds = time.perf_counter() - t0
    written = save_frames(out, vertices, faces)
    where = str(written[0]) if len(written) == 1 else f"{written[0]} .. {written[-1].name}"
    print(f"{track.n_frames} frames synthesised in {seconds:.2f} s "
          f"({1e3 * seconds / track.n_frames:.2f} ms per frame), written to {where}")


def _parse_frames(text: str, option: str) -> list[int]:
    frames = []
    for token in text.split(","):
        token = token.strip()
        if not token:
            raise InputError(f"{option} {text!r}: empty entry (expected comma-separated frame numbers, e.g. 0,12,24)")
        try:
            f = int(token)
        except ValueError:
            raise InputError(f"{option}: {token!r} is not a frame number") from None
        if f < 0:
            raise InputError(f"{option}: frame {f} is negative")
        if f in frames:
            raise InputError(f"{option}: frame {f} is listed twice")
        frames.append(f)
    return frames


def _progress(desc: str):
    """A tqdm progress callback ``(done, total)`` on stderr, or None when stderr is no terminal."""
    if not sys.stderr.isatty():
        return None
    from tqdm import tqdm

    bar = {}

    def update(done: int, total: int) -> None:
        if "bar" not in bar:
            bar["bar"] = tqdm(total=total, desc=desc, unit="fold", leave=False, file=sys.stderr)
        bar["bar"].update(done - bar["bar"].n)
        if done >= total:
            bar["bar"].close()

    return update


def _crossval(args: argparse.Namespace) -> None:
    from .report import write_json
    from .evaluation import crossval
    from .formats import save_mesh_sequence
    from .model import DEFAULT_METHOD, METHODS

    pred_path = _check_output(args.out, "--out", (".npz",))
    json_path = _check_output(args.json, "--json", (".json",))
    if pred_path.resolve() == json_path.resolve():
        raise InputError("--out and --json name the same file")
    if args.method == "all":
        methods = list(METHODS)
    elif args.method in METHODS:
        methods = [args.method]
    else:
        raise InputError(f"unknown method {args.method!r}; choose one of {', '.join(METHODS)} or all")
    ex, idx = _load_examples_and_controls(args)
    train_frames = None
    if args.train_frames is not None:
        train_frames = _parse_frames(args.train_frames, "--train-frames")
        bad = [f for f in train_frames if f >= ex.n_frames]
        if bad:
            raise InputError(f"--train-frames: frame {bad[0]} is out of range ({args.examples} has "
                             f"{ex.n_frames} frames, 0..{ex.n_frames - 1})")
        if len(train_frames) == ex.n_frames:
            raise InputError("--train-frames lists every frame: nothing is left to predict")
    fit = {"beta": args.beta}
    if args.bones is not None:
        fit["bones"] = args.bones
    detail = _detail_fit(args)
    results = []
    for m in methods:
        if detail:
            from .detail_evaluation import crossval_details

            results.append(crossval_details(ex, idx, method=m, mode=args.detail_mode, train_frames=train_frames,
                                            progress=_progress(m), **fit, **detail))
            continue
        results.append(crossval(ex, idx, method=m, train_frames=train_frames, progress=_progress(m), **fit))
    pred = next((r for r in results if r.method == DEFAULT_METHOD), results[0])
    header = {"examples": str(args.examples), "vertices": ex.n_vertices, "controls": int(len(idx))}
    if args.method == "all":
        report = {**header, "methods": [r.report() for r in results],
                  "best": min(results, key=lambda r: r.mean_rms).method, "predictions": pred.method}
    else:
        report = {**results[0].report(), **header}
    existed = pred_path.exists()
    save_mesh_sequence(pred_path, pred.vertices, getattr(pred, "faces", ex.faces), frames=pred.frames.astype(np.int64))
    try:
        write_json(json_path, report)
    except BaseException:
        if not existed:
            pred_path.unlink(missing_ok=True)
        raise
    print(f"{'method':<16} {'mean RMS':>9} {'max RMS':>9} {'train s':>8} {'synth ms':>9}")
    for r in results:
        print(f"{r.method:<16} {r.mean_rms:9.5f} {float(np.max(r.rms)):9.5f} "
              f"{float(np.mean(r.train_seconds)):8.2f} {float(np.median(r.synth_ms)):9.2f}")
    if detail:
        _print_detail_modes(results)
    kind = "leave-one-out" if train_frames is None else f"trained on frames {','.join(map(str, sorted(train_frames)))}"
    print(f"{kind}: {len(pred.frames)} frames predicted; predictions ({pred.method}) written to {pred_path}, "
          f"report to {json_path}")


def _print_detail_modes(results) -> None:
    r0 = results[0]
    print(f"detailed meshes ({r0.vertices.shape[1]} vertices, compared at {r0.compared_vertices}): "
          f"RMS, mean normal angle and local (detail) normal angle in degrees against the truth, by detail mode")
    print(f"{'method':<16} {'mode':<10} {'mean RMS':>9} {'angle':>7} {'local':>7}")
    for r in results:
        for mode, e in r.modes.items():
            print(f"{r.method:<16} {mode:<10} {float(np.mean(e['rms'])):9.5f} {float(np.mean(e['normal_angle'])):7.3f} "
                  f"{float(np.mean(e['local_normal_angle'])):7.3f}")
        e = getattr(r, "oracle", None)
        if e is not None:
            print(f"{r.method:<16} {'(oracle)':<10} {float(np.mean(e['rms'])):9.5f} {float(np.mean(e['normal_angle'])):7.3f} "
                  f"{float(np.mean(e['local_normal_angle'])):7.3f}  (the truth's own displacements on the predicted base)")


def _bench(args: argparse.Namespace) -> None:
    from .bench import run_bench
    from .report import write_json

    out = _check_output(args.json, "--json", (".json",))
    detail = _detail_fit(args)
    ex, idx = _load_examples_and_controls(args)
    if detail:
        detail["detail_mode"] = args.detail_mode
    if args.compare is not None:
        from .bench_compare import format_table, run_compare

        result = run_compare(ex, args.compare, idx, method=args.method, bones=args.bones, upsample=args.upsample,
                             frames=args.frames, rounds=args.rounds, **detail,
                             progress=lambda m: print(m, file=sys.stderr, flush=True))
        result["examples"] = str(args.examples)
        write_json(out, result)
        print(format_table(result))
        print(f"written to {out}")
        return
    result = run_bench(ex, idx, method=args.method, bones=args.bones, upsample=args.upsample,
                       frames=args.frames, **detail)
    result["examples"] = str(args.examples)
    write_json(out, result)
    ms = result["synth_ms"]
    stages = ", ".join(f"{k} {v:.2f}" for k, v in ms.items() if k != "total")
    print(f"{result['method']}: {result['vertices']} vertices, {result['bones']} bones; training "
          f"{result['train_seconds']:.2f} s; synthesis {ms['total']:.2f} ms per frame ({stages}) "
          f"over {result['frames']} novel poses on {result['cpu_count']} CPUs")
    if detail:
        print(f"details ({result['details']}, mode {result['detail_mode']}): {result['detailed_vertices']} detailed "
              f"vertices, {result['bytes_per_detailed_vertex']} bytes per detailed vertex, detail training "
              f"{result['detail_train_seconds']:.2f} s")
    print(f"written to {out}")


def _generate_hand(args: argparse.Namespace) -> None:
    from .hand import generate_hand

    t0 = time.perf_counter()
    from .info import describe

    generate_hand(args.out, seed=args.seed, resolution=args.resolution,
                  n_track_frames=args.frames, subdivisions=args.subdivisions)
    print(describe(args.out))
    print(f"written to {args.out} in {time.perf_counter() - t0:.1f} s")


def _info(args: argparse.Namespace) -> None:
    from .info import describe

    print(describe(args.path))


def _controls_suggest(args: argparse.Namespace) -> None:
    from .errors import InputError
    from .formats import load_examples, save_controls
    from .geometry import suggest_controls

    ex = load_examples(args.examples)
    if not 0 <= args.frame < ex.n_frames:
        raise InputError(f"--frame {args.frame} is out of range: {args.examples} has {ex.n_frames} frames")
    idx = suggest_controls(ex.vertices[args.frame], ex.faces, args.n)
    if args.output:
        save_controls(args.output, idx)
        print(f"{len(idx)} control points written to {args.output}")
    else:
        print("\n".join(str(i) for i in idx))


def _skeleton_suggest(args: argparse.Namespace) -> None:
    from .errors import InputError
    from .formats import load_controls, load_examples
    from .skeleton import suggest_skeleton

    _check_output(args.output, "-o", (".json",))
    try:
        ee = [int(x) for x in args.end_effectors.split(",") if x.strip()]
    except ValueError:
        raise InputError(f"--end-effectors must be comma-separated control indices, got {args.end_effectors!r}") from None
    if _is_model_file(args.examples):
        from .model import Model

        sk = suggest_skeleton(Model.load(args.examples), ee, metric=args.metric)
    else:
        ex = load_examples(args.examples)
        if not 0 <= args.frame < ex.n_frames:
            raise InputError(f"--frame {args.frame} is out of range: {args.examples} has {ex.n_frames} frames")
        controls = ex.controls if args.controls is None else load_controls(args.controls, ex.n_vertices)[0]
        if controls is None:
            raise InputError(f"{args.examples} has no control points: give --controls FILE")
        controls = np.asarray(controls)
        verts = np.asarray(ex.vertices[args.frame], dtype=np.float64)
        labels = getattr(ex, "labels", None)
        sk = suggest_skeleton(verts[controls], ee, vertices=verts, faces=ex.faces, controls=controls,
                              metric=args.metric, labels=None if labels is None else [str(x) for x in labels])
    sk.save(args.output)
    leaves = sum(1 for c in range(sk.n_controls) if all(j["parent"] != c for j in sk.joints))
    print(f"skeleton over {sk.n_controls} controls ({leaves} leaves), rooted at control {ee[0]}, "
          f"end effectors {ee}, written to {args.output}")


def _is_model_file(path) -> bool:
    try:
        with open(path, "rb") as f:
            return f.read(8) == b"SPDFMODL"
    except OSError:
        return False


def _align(args: argparse.Namespace) -> None:
    import dataclasses

    from .formats import load_controls, load_examples, save_examples
    from .geometry import align_frames

    ex = load_examples(args.examples)
    points = None
    if args.points:
        points, _ = load_controls(args.points, ex.n_vertices)
    aligned, _ = align_frames(ex.vertices, args.reference, points)
    save_examples(args.output, dataclasses.replace(ex, vertices=aligned))
    print(f"{ex.n_frames} frames aligned to frame {args.reference}, written to {args.output}")



def _animate(args: argparse.Namespace) -> None:
    from .animation import CAPTURE_BETA, CaptureSettings, animation_format, save_animation
    from .model import Model
    from .skeleton import Skeleton
    from .synthesis import check_frames_path
    from .tracks import load, load_mapping

    fmt = animation_format(args.output, args.format)
    out = Path(args.output)
    if fmt in ("npz", "obj", "ply"):
        check_frames_path(out)
    elif not out.parent.is_dir():
        raise InputError(f"cannot write {out}: folder {out.parent} does not exist")
    if fmt == "usd":
        from .usd import _pxr

        _pxr()  # fail before any work when usd-core is missing
    if args.mode != "capture":
        for option, value in (("--markers", args.markers), ("--beta", args.beta)):
            if value is not None:
                raise InputError(f"{option} applies to captured input: add --mode capture")
    model = Model.load(args.model)
    track = load(args.track, scale=args.c3d_scale)
    if args.fps is not None and args.fps != track.fps:
        from .tracks import resample

        track = resample(track, args.fps)
    ik = None if args.ik is None else Skeleton.load(args.ik, model)
    capture = None
    if args.mode == "capture":
        capture = CaptureSettings(beta=CAPTURE_BETA if args.beta is None else args.beta,
                                  mapping=None if args.markers is None else load_mapping(args.markers),
                                  filter_hz=args.filter_hz or None)
    from tqdm import tqdm

    t0 = time.perf_counter()
    with tqdm(total=track.n_frames, desc="animate", unit="frame", disable=None, file=sys.stderr, leave=False) as bar:
        result = model.animate(track, ik=ik, capture=capture, progress=lambda done, total: bar.update(done - bar.n),
                               ik_damping=args.damping, ik_method=args.ik_method)
    seconds = time.perf_counter() - t0
    written = save_animation(out, result, fmt)
    where = str(written[0]) if len(written) == 1 else f"{written[0]} .. {written[-1].name}"
    print(f"{result.n_frames} frames animated in {seconds:.2f} s ({1e3 * seconds / result.n_frames:.2f} ms per frame), "
          f"written to {where}")
    if capture is not None:
        filled = result.filled_frames
        shown = ", ".join(str(int(f)) for f in filled[:12]) + (", ..." if filled.size > 12 else "")
        print(f"capture: beta {capture.beta:g}; {filled.size} frames had markers filled" + (f" ({shown})" if filled.size else "")
              + (f"; {result.unaligned_frames.size} frames aligned from a neighbour" if result.unaligned_frames.size else ""))
    if result.ik_max_error is not None:
        print(f"IK: largest end-effector distance from its target {float(result.ik_max_error.max()):.3g} "
              f"({float(result.ik_max_error.max()) / ik.scale:.2e} of the skeleton's bounding box)")


def _export(args: argparse.Namespace) -> None:
    import warnings

    from .animation import CAPTURE_BETA, CaptureSettings
    from .export import RIG_EXTENSIONS
    from .model import Model
    from .tracks import load, load_mapping

    out = Path(args.output)
    if out.suffix.lower() not in RIG_EXTENSIONS:
        raise InputError(f"{out}: unknown export format {out.suffix!r} (expected {', '.join(RIG_EXTENSIONS)})")
    if not out.parent.is_dir():
        raise InputError(f"cannot write {out}: folder {out.parent} does not exist")
    if out.suffix.lower() in (".usd", ".usda", ".usdc"):
        from .usd import _pxr

        _pxr()  # fail before any work when usd-core is missing
    if args.mode != "capture":
        for option, value in (("--markers", args.markers), ("--beta", args.beta)):
            if value is not None:
                raise InputError(f"{option} applies to captured input: add --mode capture")
    if args.track is None:
        for option, value in (("--ik", args.ik), ("--fps", args.fps), ("--bake", args.bake or None)):
            if value is not None:
                raise InputError(f"{option} needs a track")
    model = Model.load(args.model)
    track = None if args.track is None else load(args.track)
    capture = None
    if args.mode == "capture":
        capture = CaptureSettings(beta=CAPTURE_BETA if args.beta is None else args.beta,
                                  mapping=None if args.markers is None else load_mapping(args.markers))
    details = None if args.details is None else args.details == "on"
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        r = model.export(out, track, details=details, fps=args.fps, mode=args.mode, ik=args.ik, capture=capture,
                         bake=args.bake, detail_mode=args.detail_mode, influences=args.influences,
                         ik_method=args.ik_method)
    for w in caught:
        print(f"sparsedeform: warning: {w.message}", file=sys.stderr)
    seconds = time.perf_counter() - t0
    what = (f"point cache of {r.n_frames} frames" if r.format == "usd-bake" else
            f"{r.n_joints} joints, {r.n_vertices} vertices, {r.max_influences} influences, "
            f"{r.n_blend_shapes} blend shapes, " + (f"{r.n_frames} frames" if r.n_frames else "rest pose only"))
    cut = f"; the cut to {r.max_influences} influences removed at most {100 * r.max_cut_weight:.1f}% of a vertex's weight" if r.n_blend_shapes else ""
    print(f"{r.format}: {what}{cut}; {r.bytes / 1e6:.2f} MB written to {r.path} in {seconds:.2f} s")


def _view(args: argparse.Namespace) -> None:
    from .viewer import launch_viewer

    extra = (["--ik", args.ik] if args.ik else []) + (["--synthesis", args.synthesis] if args.synthesis else [])
    code = launch_viewer(args.model, args.track, extra)
    if code != 0:
        raise SystemExit(code)
def _register(args: argparse.Namespace) -> None:
    from .formats import save_examples, save_mesh
    from .registration import register, suggest_markers
    from .report import write_json

    if args.suggest_markers is not None:
        if args.scans or args.markers or args.output:
            raise InputError("--suggest-markers takes only the template (no scans, --markers or -o)")
        idx, pts = suggest_markers(args.template, args.suggest_markers)
        print("# template_vertex,x,y,z: marker suggestions, geodesic farthest points of "
              f"{args.template}; fill in each vertex's point on a scan")
        for i, q in zip(idx, pts):
            print(f"{int(i)},{q[0]:.9g},{q[1]:.9g},{q[2]:.9g}")
        return
    if not args.scans or args.markers is None or args.output is None:
        raise InputError("register needs SCANS, --markers DIR and -o OUTPUT (or --suggest-markers N)")
    out = _check_output(args.output, "-o", (".npz",))
    json_path = _check_output(args.json or str(out.with_suffix(".json")), "--json", (".json",))
    if args.details is not None and not Path(args.details).parent.is_dir():
        raise InputError(f"--details {args.details}: folder {Path(args.details).parent} does not exist")
    if args.details is not None:
        # The detail meshes are written as DIR/<scan name>.ply: never over a scan or the template.
        for source in [args.template, *args.scans]:
            target = Path(args.details) / (Path(source).stem + ".ply")
            if _same_file(Path(source), target):
                raise InputError(f"--details {args.details}: the detail mesh {target} would overwrite the input "
                                 f"{source}; write the detail meshes to another folder")
    fit = dict(args.option)
    if args.stiffness:
        if "stiffness" in fit:
            raise InputError("give the stiffness once: --stiffness or --option stiffness=..., not both")
        fit["stiffness"] = args.stiffness
    bar = _register_progress(len(args.scans) + (0 if args.no_template else 1))
    t0 = time.perf_counter()
    try:
        reg = register(args.template, args.scans, args.markers, retile_vertices=args.retile,
                       include_template=not args.no_template, with_scale=args.scale,
                       progress=bar.update if bar else None, **fit)
    finally:
        if bar:
            bar.close()
    seconds = time.perf_counter() - t0
    save_examples(out, reg.examples)
    report = {"template": str(args.template), "scans": [str(s) for s in args.scans], "output": str(out),
              "seconds": seconds, **reg.report()}
    write_json(json_path, report)
    if args.details is not None:
        folder = Path(args.details)
        folder.mkdir(exist_ok=True)
        for name, (v, f) in zip(reg.examples.names, reg.details):
            save_mesh(folder / f"{name}.ply", v, f)
    print(f"{'example':<24} {'fit RMS':>9} {'markers':>9} {'matched':>8}")
    for e in reg.errors:
        print(f"{e['name']:<24} {e['rms_distance']:9.5f} {e['marker_rms']:9.5f} {e['matched']:8.3f}")
    print(f"{reg.examples.n_frames} examples of {reg.examples.n_vertices} vertices registered in {seconds:.1f} s, "
          f"written to {out}; fitting errors (units of the template's largest side) to {json_path}"
          + (f"; detail meshes to {args.details}" if args.details is not None else ""))


class _Bar:
    """A tqdm bar driven by ``update(done, total)``."""

    def __init__(self, total: int) -> None:
        from tqdm import tqdm

        self._bar = tqdm(total=total, desc="register", unit="scan", file=sys.stderr,
                         disable=not sys.stderr.isatty())

    def update(self, done: int, total: int) -> None:
        self._bar.update(done - self._bar.n)

    def close(self) -> None:
        self._bar.close()


def _register_progress(total: int) -> Optional[_Bar]:
    return _Bar(total)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
