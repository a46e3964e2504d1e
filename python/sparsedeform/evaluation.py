"""Leave-one-out and held-out-frame evaluation with the paper's Table 2 error measure."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np

from .errors import InputError
from .formats import ExampleSet
from .geometry import align_frames, rms_error
from .model import DEFAULT_METHOD, Model, resolve_controls

__all__ = ["CrossvalResult", "crossval"]


@dataclass
class CrossvalResult:
    """Predictions and errors of one evaluation run.

    frames      : held-out frame indices, (H,)
    vertices    : predictions in the input's own coordinate frame, (H, V, 3)
    rms         : Table 2 error of each held-out frame, (H,)
    """

    method: str
    frames: np.ndarray
    vertices: np.ndarray
    rms: np.ndarray
    train_seconds: list[float] = field(default_factory=list)
    synth_ms: list[float] = field(default_factory=list)
    n_bones: int = 0
    options: dict = field(default_factory=dict)

    @property
    def mean_rms(self) -> float:
        """Mean Table 2 error over the held-out frames."""
        return float(np.mean(self.rms))

    def report(self) -> dict:
        """The JSON report: per-frame and mean RMS, the method and the timings."""
        return {
            "method": self.method,
            "frames": [int(f) for f in self.frames],
            "rms": [float(e) for e in self.rms],
            "mean_rms": self.mean_rms,
            "bones": self.n_bones,
            "train_seconds": {"mean": float(np.mean(self.train_seconds)), "total": float(np.sum(self.train_seconds)),
                              "folds": len(self.train_seconds)},
            "synth_ms": {"median": float(np.median(self.synth_ms)), "mean": float(np.mean(self.synth_ms))},
            "options": self.options,
        }



def crossval_folds(n_frames: int, train_frames=None) -> list[tuple[list[int], list[int]]]:
    """The (train, held-out) frame lists of an evaluation: leave-one-out over every frame
    without ``train_frames``, else one fold training on those and holding out the rest."""
    if train_frames is None:
        return [([f for f in range(n_frames) if f != h], [h]) for h in range(n_frames)]
    train = sorted({int(f) for f in train_frames})
    bad = [f for f in train if not 0 <= f < n_frames]
    if bad:
        raise InputError(f"train frame {bad[0]} is out of range (there are {n_frames} frames)")
    held = [f for f in range(n_frames) if f not in set(train)]
    if not held:
        raise InputError("every frame is a training frame: nothing is left to predict")
    return [(train, held)]

def crossval(examples: ExampleSet, controls=None, *, method: Optional[str] = None,
             train_frames: Optional[Sequence[int]] = None, progress=None, **fit_options) -> CrossvalResult:
    """Evaluate ``method`` on ``examples``.

    Without ``train_frames``: leave-one-out over every frame (train on the others, predict
    it). With ``train_frames``: train once on those and predict every other frame.

    Every frame is first rigidly aligned to frame 0 (Kabsch over all vertices, the Table 2
    convention); the model sees the held-out frame's control positions in that frame, the
    error is measured there (in units of frame 0's largest bounding-box side), and the
    prediction is mapped back to the frame's own coordinates.
    """
    ex = examples
    if ex.n_frames < 2:
        raise InputError(f"{ex.source}: evaluation needs at least 2 frames, got {ex.n_frames}")
    idx = resolve_controls(ex, controls)
    aligned, transforms = align_frames(ex.vertices, 0)
    method = DEFAULT_METHOD if method is None else method
    folds = crossval_folds(ex.n_frames, train_frames)
    frames, preds, errors, train_s, synth_ms = [], [], [], [], []
    n_bones = 0
    options = {}
    beta = None
    for k, (train, held) in enumerate(folds):
        t0 = time.perf_counter()
        train_set = ExampleSet(aligned[train], ex.faces)
        model = Model.fit(train_set, controls=idx, method=method, align=False, **fit_options)
        train_s.append(time.perf_counter() - t0)
        n_bones = model.n_bones
        options = model.options
        beta = model.beta
        for h in held:
            t1 = time.perf_counter()
            p = model.synthesize(aligned[h][idx])
            synth_ms.append(1e3 * (time.perf_counter() - t1))
            errors.append(rms_error(p, aligned[h], aligned[0]))
            preds.append(transforms[h].inverse().apply(p))
            frames.append(h)
        if progress is not None:
            progress(k + 1, len(folds))
    order = np.argsort(frames)
    return CrossvalResult(
        method=method,
        frames=np.asarray(frames)[order],
        vertices=np.stack(preds)[order],
        rms=np.asarray(errors)[order],
        train_seconds=train_s,
        synth_ms=synth_ms,
        n_bones=n_bones,
        options=dict(options, beta=beta),
    )
