"""The README's quick start, step by step: the CLI, then Python, then the viewer.

    python examples/quickstart.py [--work DIR]

Runs in a few seconds in DIR (default ``example-output/quickstart``). The viewer steps run
when ``sparsedeform-viewer`` is installed (``cargo install --locked --path viewer``): the
headless screenshot always, the interactive window only with ``--window``.
``tests/test_docs.py`` checks that the README's quick-start lines are the ones below.
"""

import argparse
import os
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

CLI = """
sparsedeform generate hand --out hand --resolution small --frames 24
sparsedeform train hand/examples.npz -o hand.model
sparsedeform synth hand.model hand/track.npz -o frames.npz
sparsedeform crossval hand/examples.npz --method local --out pred.npz --json crossval.json
sparsedeform info hand.model
sparsedeform export hand.model hand/track.npz -o hand.glb
"""

VIEWER = """
sparsedeform view hand.model hand/track.npz --ik hand/skeleton.json
sparsedeform-viewer hand.model hand/track.npz --screenshot frame.png --frame 3
"""


def python_steps() -> None:
    import sparsedeform as sd

    examples = sd.load_examples("hand/examples.npz")
    model = sd.Model.fit(examples)
    track = sd.load_track("hand/track.npz")
    mesh = model.synthesize(track.positions[0])
    sd.save_mesh("frame0.obj", mesh, model.faces)
    model.save("hand2.model")
    print(sd.crossval(examples, method="ridge").mean_rms)


def _command(name: str) -> str:
    """The installed command: on PATH, else beside this Python (a venv that is not activated)."""
    if name == "sparsedeform-viewer" and os.environ.get("SPARSEDEFORM_VIEWER"):
        return os.environ["SPARSEDEFORM_VIEWER"]
    found = shutil.which(name) or shutil.which(name, path=str(Path(sys.executable).parent))
    if found is None:
        raise SystemExit(f"`{name}` is not installed")
    return found


def run(line: str) -> None:
    argv = shlex.split(line)
    print("$", line, flush=True)
    subprocess.run([_command(argv[0])] + argv[1:], check=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", default="example-output/quickstart", help="folder to run in")
    ap.add_argument("--window", action="store_true", help="also open the viewer's window")
    args = ap.parse_args()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    os.chdir(work)

    for line in CLI.strip().splitlines():
        run(line)
    python_steps()
    have_viewer = bool(os.environ.get("SPARSEDEFORM_VIEWER") or shutil.which("sparsedeform-viewer"))
    for line in VIEWER.strip().splitlines():
        if not have_viewer:
            print(f"skipped (sparsedeform-viewer is not installed): {line}")
        elif line.startswith("sparsedeform view ") and not args.window:
            print(f"skipped (opens a window; --window to run it): {line}")
        else:
            run(line)


if __name__ == "__main__":
    main()
