"""Shared by the examples: the small demo hand, generated once into ``WORK/hand``.

Not an example itself; each example calls :func:`small_hand` when no data is given. The
small hand (2,880 vertices, 14 example poses, 20 labelled controls) builds in a few seconds.
"""

from __future__ import annotations

from pathlib import Path

import sparsedeform as sd


def small_hand(work: Path, frames: int = 24) -> Path:
    """The folder of the small demo hand (examples.npz, track.npz, skeleton.json, ...)."""
    out = Path(work) / "hand"
    if not (out / "examples.npz").is_file():
        sd.generate_hand(out, resolution="small", n_track_frames=frames)
    return out
