"""The synthesis benchmark: training time and per-stage synthesis time on novel poses.

The paper reports per-frame synthesis times of its hand (about 50K vertices) split into the
bone rotations (regression), the Poisson translation solve and the skinning. :func:`run_bench`
measures the same stages with :meth:`Model.synthesize_timed`, optionally after Loop
subdivision of the examples to reach that scale (``upsample``). With ``details`` it trains the
fine-scale layer too and times the detailed frame (:meth:`Model.synthesize_detailed_timed`):
the stages ``subdivide`` and ``normals_displace`` (the normals of the subdivided base and
the displacements along them, one fused pass) join the three above in ``synth_ms``
and in its ``total``.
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
#: The further stages of a detailed benchmark (Eq. 4).
DETAIL_STAGES = ("subdivide", "normals_displace")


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
              upsample: int = 0, frames: int = 50, details=None, subdivisions: int = 1,
              detail_mode: str = "predicted", **fit_options) -> dict:
    """Train once and time the synthesis of ``frames`` novel poses.

    Parameters
    ----------
    examples : ExampleSet or path
        The example poses (with controls, or give ``controls``).
    controls : (K,) int, path, or None
        Control vertex indices or a control-point file; default: the example set's.
    method, bones, **fit_options
        Passed to :meth:`Model.fit`.
    upsample : int
        Loop-subdivide every example this many times first (0..4), to reach a larger scale.
    details : None, "smooth" or high-res meshes
        Train and time the fine-scale layer too (see :meth:`Model.fit`); high-res meshes are
        not upsampled, so use them with ``upsample=0``.
    subdivisions : int
        Loop levels of the detailed mesh over the (upsampled) base, 0..2 (with ``details``).
    detail_mode : str
        The detail mode timed (default ``predicted``).
    frames : int
        Poses to time: the examples' control positions after rigid alignment to frame 0,
        interpolated between consecutive examples (:func:`interpolated_poses`).

    Returns
    -------
    dict
        ``method``, ``examples`` (source), ``vertices``, ``triangles``, ``controls``, ``bones``,
        ``upsample``, ``frames``, ``train_seconds``, ``synth_ms`` ({stage: median ms} for
        rotations, translations, skinning and ``total``, the median of the per-frame sum),
        ``synth_ms_min`` (the same with the fastest frame, the uncontended cost on a shared
        machine), ``synth_wall_ms`` (median wall-clock ms of a whole call), ``options``, and the
        :func:`machine_info` fields. With ``details`` also ``details`` (the source),
        ``subdivisions``, ``detail_mode``, ``detailed_vertices``, ``bytes_per_detailed_vertex``,
        ``memory_bytes_per_detailed_vertex`` (with the operators built on loading),
        ``frame_bytes_per_detailed_vertex`` (the bytes one detailed frame reads or writes),
        ``model_bytes``, ``base_train_seconds`` (the same model without details, trained
        separately), ``detail_train_seconds`` (the difference), ``ray_fallbacks``, and the
        detail stages in ``synth_ms``.
    """
    ex = examples if isinstance(examples, ExampleSet) else load_examples(examples)
    if isinstance(frames, bool) or not isinstance(frames, (int, np.integer)) or frames < 1:
        raise InputError(f"frames must be a positive integer, got {frames!r}")
    if isinstance(upsample, bool) or not isinstance(upsample, (int, np.integer)) or not 0 <= upsample <= 4:
        raise InputError(f"upsample must be an integer in 0..4, got {upsample!r}")
    if details is not None:
        from .details import check_detail_mode

        check_detail_mode(detail_mode)
        if not (isinstance(details, str) and details == "smooth") and upsample:
            raise InputError("high-res detail meshes cannot be combined with upsample (they would no longer "
                             "match the upsampled examples); use details='smooth' or upsample=0")
    if ex.n_frames < 2:
        raise InputError(f"{ex.source}: the benchmark interpolates between examples and needs at least 2, "
                         f"got {ex.n_frames}")
    idx = resolve_controls(ex, controls)
    method = DEFAULT_METHOD if method is None else method

    ex = subdivided_examples(ex, int(upsample))
    aligned, transforms = align_frames(ex.vertices, 0)
    train_set = ExampleSet(aligned, ex.faces)
    detail_fit = {}
    if details is not None:
        from .details import resolve_details

        source = resolve_details(details, ex.n_frames)
        if source != "smooth":
            source.vertices = [t.apply(v) for t, v in zip(transforms, source.vertices)]
        detail_fit = {"details": source, "subdivisions": subdivisions}
    t0 = time.perf_counter()
    model = Model.fit(train_set, controls=idx, method=method, bones=bones, align=False, **detail_fit, **fit_options)
    train_seconds = time.perf_counter() - t0

    poses = interpolated_poses(aligned[:, idx], int(frames))
    if details is None:
        def timed(p):
            return model.synthesize_timed(p)[1]
    else:
        def timed(p):
            return model.synthesize_detailed_timed(p, detail_mode)[2]
    timed(poses[0])  # warm-up: first-touch allocations, caches
    stages: dict[str, list[float]] = {}
    walls = []
    for p in poses:
        t1 = time.perf_counter()
        seconds = timed(p)
        walls.append(time.perf_counter() - t1)
        for name, s in seconds.items():
            stages.setdefault(name, []).append(float(s))
    totals = np.sum([stages[name] for name in stages], axis=0)
    synth_ms = {name: 1e3 * float(np.median(stages[name])) for name in stages}
    synth_ms["total"] = 1e3 * float(np.median(totals))
    # The fastest frame of each stage: the best estimate of the uncontended cost on a shared machine.
    synth_ms_min = {name: 1e3 * float(np.min(stages[name])) for name in stages}
    synth_ms_min["total"] = 1e3 * float(np.min(totals))
    result = {
        "method": model.method,
        "examples": ex.source,
        "n_examples": ex.n_frames,
        "vertices": ex.n_vertices,
        "triangles": ex.n_faces,
        "controls": int(len(idx)),
        "bones": model.n_bones,
        "upsample": int(upsample),
        "frames": int(frames),
        "train_seconds": train_seconds,
        "synth_ms": synth_ms,
        "synth_ms_min": synth_ms_min,
        "synth_wall_ms": 1e3 * float(np.median(walls)),
        "options": dict(model.options, beta=model.beta),
        **machine_info(),
    }
    if details is not None:
        info = model.detail_info
        t0 = time.perf_counter()
        Model.fit(train_set, controls=idx, method=method, bones=bones, align=False, **fit_options)
        base_seconds = time.perf_counter() - t0
        model_bytes = len(model.to_bytes())
        result.update({
            "details": "smooth" if isinstance(details, str) and details == "smooth" else str(getattr(source, "source", "meshes")),
            "subdivisions": int(info["levels"]),
            "detail_mode": detail_mode,
            "detailed_vertices": int(info["detailed_vertices"]),
            "bytes_per_detailed_vertex": int(info["bytes_per_vertex"]),
            # With the operators rebuilt on loading (subdivision stencils, normal fans).
            "memory_bytes_per_detailed_vertex": (int(info["bytes_per_vertex"]) * int(info["detailed_vertices"])
                                                 + int(info.get("operator_bytes", 0))) / int(info["detailed_vertices"]),
            # What one detailed frame reads or writes: model data, operators, base, buffers.
            "frame_bytes_per_detailed_vertex": int(info.get("frame_bytes", 0)) / int(info["detailed_vertices"]),
            "model_bytes": model_bytes,
            "base_train_seconds": base_seconds,
            "detail_train_seconds": train_seconds - base_seconds,
            "ray_fallbacks": int(info["fallbacks"]),
            "rays": int(info["rays"]),
        })
    return result
