"""The ``sparsedeform`` command line.

Every command validates its input and fails with a one-line message naming the problem and
a non-zero exit code, never a traceback; outputs are written atomically.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Optional, Sequence

from .errors import SparseDeformError

EXIT_ERROR = 1
EXIT_USAGE = 2


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of the ``sparsedeform`` command; returns the exit code."""
    parser = _parser()
    args = parser.parse_args(argv)
    if not hasattr(args, "run"):
        parser.print_help(sys.stderr)
        return EXIT_USAGE
    try:
        args.run(args)
    except SparseDeformError as e:
        print(f"sparsedeform: error: {e}", file=sys.stderr)
        return EXIT_ERROR
    except OSError as e:
        print(f"sparsedeform: error: {e.strerror or e}: {e.filename or ''}".rstrip(": "), file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print("sparsedeform: interrupted", file=sys.stderr)
        return 130
    return 0


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sparsedeform",
        description="Detail-preserving controllable deformation from sparse examples.",
    )
    from . import __version__

    p.add_argument("--version", action="version", version=f"sparsedeform {__version__}")
    sub = p.add_subparsers(title="commands", metavar="COMMAND")

    demo = sub.add_parser("demo", help="run the main job on the built-in demo hand")
    demo.add_argument("--out", default="sparsedeform-demo", help="output folder (default: %(default)s)")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--resolution", choices=["default", "small"], default="default")
    demo.set_defaults(run=_demo)

    gen = sub.add_parser("generate", help="generate built-in data sets")
    gsub = gen.add_subparsers(title="data sets", metavar="DATASET")
    hand = gsub.add_parser("hand", help="the procedural demo hand (examples, details, skeleton, track, truth)")
    hand.add_argument("--out", required=True, help="output folder")
    hand.add_argument("--seed", type=int, default=0)
    hand.add_argument("--resolution", choices=["default", "small"], default="default")
    hand.add_argument("--frames", type=int, default=120, help="test-track frames (default: %(default)s)")
    hand.add_argument("--subdivisions", type=int, choices=[1, 2], default=1,
                      help="Loop levels of the high-res mesh (default: %(default)s)")
    hand.set_defaults(run=_generate_hand)

    info = sub.add_parser("info", help="describe a file or example folder")
    info.add_argument("path")
    info.set_defaults(run=_info)

    ctl = sub.add_parser("controls", help="control-point tools")
    csub = ctl.add_subparsers(title="actions", metavar="ACTION")
    sug = csub.add_parser("suggest", help="suggest control vertices by geodesic farthest-point sampling")
    sug.add_argument("examples", help="example set (.npz, mesh folder or mesh file)")
    sug.add_argument("-n", type=int, default=16, help="number of control points (default: %(default)s)")
    sug.add_argument("--frame", type=int, default=0, help="frame to sample on (default: %(default)s)")
    sug.add_argument("-o", "--output", help="write the indices to this text file (default: print)")
    sug.set_defaults(run=_controls_suggest)

    al = sub.add_parser("align", help="rigidly align every example to a reference frame")
    al.add_argument("examples")
    al.add_argument("--reference", type=int, default=0, help="reference frame (default: %(default)s)")
    al.add_argument("--points", help="control-point file of corresponding vertices to align on (default: all)")
    al.add_argument("-o", "--output", required=True, help="aligned example set (.npz)")
    al.set_defaults(run=_align)
    return p


def _demo(args: argparse.Namespace) -> None:
    from .hand import generate_hand

    out = Path(args.out)
    t0 = time.perf_counter()
    from .info import describe

    generate_hand(out / "hand", seed=args.seed, resolution=args.resolution)
    dt = time.perf_counter() - t0
    print(describe(out / "hand"))
    print(f"demo hand generated in {out / 'hand'} in {dt:.1f} s")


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


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
