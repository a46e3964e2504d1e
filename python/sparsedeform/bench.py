"""The synthesis benchmark: training time and per-stage synthesis time on novel poses.

The paper reports per-frame synthesis times of its hand (about 50K vertices) split into the
bone rotations (regression), the Poisson translation solve and the skinning. :func:`run_bench`
measures the same stages with :meth:`Model.synthesize_timed`, optionally after Loop
subdivision of the examples to reach that scale.
"""

from __future__ import annotations

import os
import platform
import sys
import time
from typing import Optional

import numpy as np

from .errors import InputError
from .formats import ExampleSet, load_examples
from .geometry import align_frames, loop_subdivide
from .model import DEFAULT_METHOD, Model, resolve_controls

__all__ = ["run_bench", "subdivided_examples", "interpolated_poses", "machine_info"]

#: The stages every benchmark reports (``synth_ms`` also has ``total``, their per-frame sum).
STAGES = ("rotations", "translations", "skinning")


def subdivided_examples(examples: ExampleSet, levels: int) -> ExampleSet:
    """Every frame Loop-subdivided ``levels`` times with the same (shared) faces.

    Loop keeps the old vertices first, so vertex indices (the controls) stay valid; they move
    a little (Loop's smoothing), the same way in every frame.
    """
    if levels == 0:
        return examples
    frames, faces = [], None
    for v in examples.vertices:
        sv, faces = loop_subdivide(v, examples.faces, levels)
        frames.append(sv)
    return ExampleSet(np.stack(frames), faces, controls=examples.controls, labels=examples.labels,
                      names=examples.names, source=examples.source)


def interpolated_poses(controls: np.ndarray, n: int) -> np.ndarray:
    """``n`` control poses interpolated linearly between consecutive examples.

    controls : (F, K, 3), F >= 2, aligned to a common frame.
    Pose j sits at ``s = (j + 1/2) (F - 1) / n`` along the example sequence: between examples
    ``floor(s)`` and ``floor(s) + 1``, so the poses are novel and evenly spread. Returns (n, K, 3).
    """
    c = np.asarray(controls, dtype=np.float64)
    if len(c) < 2:
        raise InputError(f"interpolating poses needs at least 2 examples, got {len(c)}")
    s = (np.arange(n) + 0.5) * (len(c) - 1) / n
    k = np.minimum(np.floor(s).astype(np.int64), len(c) - 2)
    u = (s - k)[:, None, None]
    return (1.0 - u) * c[k] + u * c[k + 1]


def machine_info() -> dict:
    """Where a benchmark ran: CPU count, platform, Python and package versions."""
    from . import __version__

    return {
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "machine": platform.machine(),
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "sparsedeform": __version__,
        "rayon_threads": os.environ.get("RAYON_NUM_THREADS"),
    }


def run_bench(examples, controls=None, *, method: Optional[str] = None, bones: Optional[int] = None,
              subdivisions: int = 0, frames: int = 50, **fit_options) -> dict:
    """Train once and time the synthesis of ``frames`` novel poses.

    Parameters
    ----------
    examples : ExampleSet or path
        The example poses (with controls, or give ``controls``).
    controls : (K,) int, path, or None
        Control vertex indices or a control-point file; default: the example set's.
    method, bones, **fit_options
        Passed to :meth:`Model.fit`.
    subdivisions : int
        Loop-subdivide every example this many times first (0..4).
    frames : int
        Poses to time: the examples' control positions after rigid alignment to frame 0,
        interpolated between consecutive examples (:func:`interpolated_poses`).

    Returns
    -------
    dict
        ``method``, ``examples`` (source), ``vertices``, ``triangles``, ``controls``, ``bones``,
        ``subdivisions``, ``frames``, ``train_seconds``, ``synth_ms`` ({stage: median ms} for
        rotations, translations, skinning and ``total``, the median of the per-frame sum),
        ``synth_wall_ms`` (median wall-clock ms of a whole call), ``options``, and the
        :func:`machine_info` fields.
    """
    ex = examples if isinstance(examples, ExampleSet) else load_examples(examples)
    if isinstance(frames, bool) or not isinstance(frames, (int, np.integer)) or frames < 1:
        raise InputError(f"frames must be a positive integer, got {frames!r}")
    if isinstance(subdivisions, bool) or not isinstance(subdivisions, (int, np.integer)) or not 0 <= subdivisions <= 4:
        raise InputError(f"subdivisions must be an integer in 0..4, got {subdivisions!r}")
    if ex.n_frames < 2:
        raise InputError(f"{ex.source}: the benchmark interpolates between examples and needs at least 2, "
                         f"got {ex.n_frames}")
    idx = resolve_controls(ex, controls)
    method = DEFAULT_METHOD if method is None else method

    ex = subdivided_examples(ex, int(subdivisions))
    aligned, _ = align_frames(ex.vertices, 0)
    train_set = ExampleSet(aligned, ex.faces)
    t0 = time.perf_counter()
    model = Model.fit(train_set, controls=idx, method=method, bones=bones, align=False, **fit_options)
    train_seconds = time.perf_counter() - t0

    poses = interpolated_poses(aligned[:, idx], int(frames))
    model.synthesize_timed(poses[0])  # warm-up: first-touch allocations, caches
    stages: dict[str, list[float]] = {}
    walls = []
    for p in poses:
        t1 = time.perf_counter()
        _, seconds = model.synthesize_timed(p)
        walls.append(time.perf_counter() - t1)
        for name, s in seconds.items():
            stages.setdefault(name, []).append(float(s))
    totals = np.sum([stages[name] for name in stages], axis=0)
    synth_ms = {name: 1e3 * float(np.median(stages[name])) for name in stages}
    synth_ms["total"] = 1e3 * float(np.median(totals))
    return {
        "method": model.method,
        "examples": ex.source,
        "n_examples": ex.n_frames,
        "vertices": ex.n_vertices,
        "triangles": ex.n_faces,
        "controls": int(len(idx)),
        "bones": model.n_bones,
        "subdivisions": int(subdivisions),
        "frames": int(frames),
        "train_seconds": train_seconds,
        "synth_ms": synth_ms,
        "synth_wall_ms": 1e3 * float(np.median(walls)),
        "options": dict(model.options, beta=model.beta),
        **machine_info(),
    }
