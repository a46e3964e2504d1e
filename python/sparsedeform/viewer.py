"""Launching the native viewer, ``sparsedeform-viewer`` (the Rust binary in ``viewer/``).

The viewer is a separate program (no Python at run time): it is found through the
``SPARSEDEFORM_VIEWER`` environment variable (a path to the binary) or on ``PATH``; install
it with ``cargo install --locked --path viewer`` from the repository root.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path
from typing import Optional, Sequence, Union

from .errors import InputError

__all__ = ["VIEWER_ENV", "INSTALL_HINT", "find_viewer", "launch_viewer", "render_preview"]

#: Environment variable naming the viewer binary (overrides ``PATH``).
VIEWER_ENV = "SPARSEDEFORM_VIEWER"
#: How to install the viewer, for error messages.
INSTALL_HINT = "install it with `cargo install --locked --path viewer` from the repository root"

PathLike = Union[str, "os.PathLike[str]"]


def find_viewer() -> Path:
    """The viewer binary: ``$SPARSEDEFORM_VIEWER`` if set, else ``sparsedeform-viewer`` on ``PATH``.

    Raises
    ------
    InputError
        The variable names no executable file, or the binary is not on ``PATH``.
    """
    named = os.environ.get(VIEWER_ENV)
    if named:
        path = Path(named)
        if not (path.is_file() and os.access(path, os.X_OK)):
            raise InputError(f"{VIEWER_ENV}={named} is not an executable file; {INSTALL_HINT}")
        return path
    found = shutil.which("sparsedeform-viewer")
    if found is None:
        raise InputError(f"the viewer `sparsedeform-viewer` is not installed (not on PATH, "
                         f"{VIEWER_ENV} unset); {INSTALL_HINT}")
    return Path(found)


def launch_viewer(model: PathLike, track: Optional[PathLike] = None, extra: Sequence[str] = ()) -> int:
    """Run the viewer on ``model`` (and ``track``) and wait for it; its exit code.

    The files are checked to exist first, so a typo fails here with a clear message; their
    content is the viewer's to validate (it prints its own one-line errors).
    """
    for path in (model, track):
        if path is not None and not Path(path).is_file():
            raise InputError(f"{path}: no such file")
    args = [str(find_viewer()), str(model)] + ([str(track)] if track is not None else []) + list(extra)
    return subprocess.run(args, check=False).returncode


def render_preview(model: PathLike, track: PathLike, out_png: PathLike, frame: int = 0,
                   size: str = "640x480", timeout: float = 120.0) -> str:
    """Render one track frame with the viewer's headless mode into ``out_png``; never raises.

    Returns a one-line note for the log: where the image went, or why there is none (the
    viewer is not installed, or it failed), so a missing viewer never fails the caller.
    """
    try:
        viewer = find_viewer()
    except InputError as e:
        return f"preview skipped: {e}"
    args = [str(viewer), str(model), str(track), "--screenshot", str(out_png), "--frame", str(int(frame)),
            "--size", size]
    try:
        p = subprocess.run(args, capture_output=True, text=True, timeout=timeout, check=False)
    except (OSError, subprocess.TimeoutExpired) as e:
        return f"preview failed: {e}"
    if p.returncode != 0:
        last = (p.stderr.strip().splitlines() or [f"exit code {p.returncode}"])[-1]
        return f"preview failed: {last}"
    return f"preview image: {out_png}"
