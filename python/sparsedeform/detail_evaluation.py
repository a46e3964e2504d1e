"""Cross-validation of the fine-scale layer: RMS and normal-angle error of detailed predictions.

What is compared with what:

- ``details="smooth"``: the truth is the original (unsmoothed) held-out example. The detailed
  prediction has ``4^L`` times the triangles; Loop subdivision keeps the coarse vertices first,
  so its first ``V`` vertices correspond to the example's vertices, and both measures are taken
  there: the RMS vertex distance (Table 2 units) and the angle between the prediction's vertex
  normal (on the detailed mesh) and the truth's (on the original mesh). With ``L = 0`` this is
  every vertex of one topology.
- separate high-res meshes (the demo hand's ``details.npz``): the truth is the held-out
  example's high-res mesh, which must have the detailed mesh's topology (e.g. one Loop level
  of the low-res one, with ``subdivisions`` matching); every vertex is compared.

Besides the plain normal angle, ``local_normal_angle`` compares the normals in the frame of
each mesh's own smooth base (:func:`~sparsedeform.details.local_normal_angles`): the truth's
base is the truth smoothed as at training (``smooth``) or the low-res truth Loop-subdivided
(high-res meshes); the prediction's is its subdivided base. It measures the detail alone, where
the plain angle is dominated by the large-scale error when that is large (the face).

Every mode of :data:`~sparsedeform.details.DETAIL_MODES` is measured from the same trained
models (``cascaded`` only for bone methods), so one run gives the whole comparison table.

``oracle`` (not a detail mode: it needs the truth) adds the held-out truth's own
displacements to the predicted base: ``h = (truth − truth base)·n`` per detailed vertex, along
the area-weighted normals as the layer does, added along the predicted base's normals. It is the
best any displacement predictor could do on this base, so it bounds what a better detail model
can gain over ``none``. It needs a truth of the detailed topology (``smooth`` with 0 levels, or
high-res meshes); otherwise it is absent.
The low-res (``base``) RMS against the low-res truth (the original examples) is reported too.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np

from .details import (DEFAULT_DETAIL_MODE, DETAIL_MODES, _core_normals, check_detail_mode, local_normal_angles,
                      resolve_details, smooth_mesh)
from .errors import InputError
from .evaluation import crossval_folds
from .formats import ExampleSet
from .geometry import align_frames, rms_error
from .model import DEFAULT_METHOD, Model, resolve_controls

__all__ = ["DetailCrossvalResult", "crossval_details"]


@dataclass
class DetailCrossvalResult:
    """Predictions and errors of one detailed evaluation run.

    frames          : held-out frames (H,)
    vertices        : detailed predictions of ``mode`` in the input's own frame (H, V', 3)
    faces           : the detailed mesh's triangles (T', 3)
    base_rms        : Table 2 error of the base against the low-res truth (H,)
    modes           : {mode: {"rms": (H,), "normal_angle": (H,) mean degrees}}
    oracle          : the same for the truth's own displacements on the predicted base, or None
    """

    method: str
    mode: str
    frames: np.ndarray
    vertices: np.ndarray
    faces: np.ndarray
    base_rms: np.ndarray
    modes: dict
    compared_vertices: int
    detail_info: dict = field(default_factory=dict)
    train_seconds: list[float] = field(default_factory=list)
    synth_ms: list[float] = field(default_factory=list)
    n_bones: int = 0
    options: dict = field(default_factory=dict)
    oracle: Optional[dict] = None

    @property
    def rms(self) -> np.ndarray:
        """(H,) Table 2 error of each held-out frame in ``mode``."""
        return self.modes[self.mode]["rms"]

    @property
    def mean_rms(self) -> float:
        """Mean Table 2 error in ``mode``."""
        return float(np.mean(self.rms))

    @property
    def mean_normal_angle(self) -> float:
        """Mean angle (degrees) between predicted and true vertex normals in ``mode``."""
        return float(np.mean(self.modes[self.mode]["normal_angle"]))

    def report(self) -> dict:
        """The JSON report: the chosen mode's errors, every mode's, and the base's."""
        return {
            "method": self.method,
            "detail_mode": self.mode,
            "frames": [int(f) for f in self.frames],
            "rms": [float(e) for e in self.rms],
            "mean_rms": self.mean_rms,
            "mean_normal_angle": self.mean_normal_angle,
            "base_rms": [float(e) for e in self.base_rms],
            "mean_base_rms": float(np.mean(self.base_rms)),
            "details": {
                "compared_vertices": self.compared_vertices,
                "detailed_vertices": int(self.vertices.shape[1]),
                **self.detail_info,
                "modes": {m: {"mean_rms": float(np.mean(v["rms"])), "mean_normal_angle": float(np.mean(v["normal_angle"])),
                              "mean_local_normal_angle": float(np.mean(v["local_normal_angle"])),
                              "rms": [float(e) for e in v["rms"]], "normal_angle": [float(e) for e in v["normal_angle"]],
                              "local_normal_angle": [float(e) for e in v["local_normal_angle"]]}
                          for m, v in self.modes.items()},
                "oracle": None if self.oracle is None else {
                    "mean_rms": float(np.mean(self.oracle["rms"])),
                    "mean_normal_angle": float(np.mean(self.oracle["normal_angle"])),
                    "mean_local_normal_angle": float(np.mean(self.oracle["local_normal_angle"])),
                    "rms": [float(e) for e in self.oracle["rms"]],
                    "normal_angle": [float(e) for e in self.oracle["normal_angle"]],
                    "local_normal_angle": [float(e) for e in self.oracle["local_normal_angle"]]},
            },
            "bones": self.n_bones,
            "train_seconds": {"mean": float(np.mean(self.train_seconds)), "total": float(np.sum(self.train_seconds)),
                              "folds": len(self.train_seconds)},
            "synth_ms": {"median": float(np.median(self.synth_ms)), "mean": float(np.mean(self.synth_ms))},
            "options": self.options,
        }


def crossval_details(examples: ExampleSet, controls=None, *, details, detail_faces=None,
                     method: Optional[str] = None, mode: str = DEFAULT_DETAIL_MODE,
                     train_frames: Optional[Sequence[int]] = None, progress=None,
                     **fit_options) -> DetailCrossvalResult:
    """Leave-one-out (or held-out frames) evaluation of a model with details.

    ``details`` is ``"smooth"`` or one high-res mesh per example (see
    :func:`~sparsedeform.details.resolve_details`); ``mode`` picks the detailed predictions
    returned (all modes are measured). Frames are rigidly aligned to frame 0 as in
    :func:`~sparsedeform.evaluation.crossval`; a detail mesh gets its example's transform.
    ``fit_options`` go to :meth:`Model.fit` (``subdivisions``, ``smoothing``, ``bones``, ...).
    """
    ex = examples
    check_detail_mode(mode)
    if ex.n_frames < 2:
        raise InputError(f"{ex.source}: evaluation needs at least 2 frames, got {ex.n_frames}")
    source = resolve_details(details, ex.n_frames, detail_faces)
    if source is None:
        raise InputError("crossval_details needs details ('smooth' or high-res meshes)")
    idx = resolve_controls(ex, controls)
    aligned, transforms = align_frames(ex.vertices, 0)
    method = DEFAULT_METHOD if method is None else method
    high = None
    if source != "smooth":
        high = [t.apply(v) for t, v in zip(transforms, source.vertices)]
    folds = crossval_folds(ex.n_frames, train_frames)
    reference = aligned[0]
    frames, preds, base_rms, train_s, synth_ms = [], [], [], [], []
    per_mode: dict[str, dict[str, list]] = {}
    oracle: Optional[dict[str, list]] = {"rms": [], "normal_angle": [], "local_normal_angle": []}
    model = None
    compared = 0
    for k, (train, held) in enumerate(folds):
        t0 = time.perf_counter()
        train_set = ExampleSet(aligned[train], ex.faces)
        if high is None:
            d = "smooth"
            model = Model.fit(train_set, controls=idx, method=method, align=False, details=d, **fit_options)
        else:
            d = [high[f] for f in train]
            model = Model.fit(train_set, controls=idx, method=method, align=False, details=d,
                              detail_faces=[source.faces[f] for f in train], **fit_options)
        train_s.append(time.perf_counter() - t0)
        faces_d = model.detailed_faces
        modes = [m for m in DETAIL_MODES if m != "cascaded" or model.detail_info["cascaded"]]
        if mode not in modes:
            raise InputError(f"detail mode {mode!r} needs a bone method; {method} has no bones")
        for h in held:
            c = aligned[h][idx]
            if high is None:
                truth, truth_faces, n_cmp = aligned[h], ex.faces, ex.n_vertices
            else:
                truth, truth_faces = high[h], source.faces[h]
                if truth.shape[0] != model.detail_info["detailed_vertices"] or not np.array_equal(truth_faces, faces_d):
                    raise InputError(
                        f"{source.source}: detail mesh {h} does not have the detailed mesh's topology "
                        f"({truth.shape[0]} vertices vs {model.detail_info['detailed_vertices']}); crossval compares "
                        f"vertex by vertex, so the high-res truth must be the base Loop-subdivided "
                        f"{model.detail_levels} times (set subdivisions to match)")
                n_cmp = truth.shape[0]
            compared = n_cmp
            outputs = {m: model.synthesize_detailed(c, m) for m in modes}
            tn = _core_normals(truth, truth_faces)[:n_cmp]
            if high is None:
                sm = model.detail_info["smoothing"]
                truth_base = smooth_mesh(truth, truth_faces, idx, iterations=sm["iterations"], lambda_=sm["lambda"],
                                         mu=sm["mu"], normal_only=sm["normal_only"])
                tbn = _core_normals(truth_base, truth_faces)[:n_cmp]
            else:
                from .geometry import loop_subdivide

                sub, sub_faces = loop_subdivide(aligned[h], ex.faces, model.detail_levels)
                tbn = _core_normals(sub, sub_faces)[:n_cmp]
                truth_base = sub
            pbn = _core_normals(outputs["none"][1], faces_d)[:n_cmp]
            if oracle is not None and truth.shape[0] == len(outputs["none"][1]):
                # The truth's own displacements over its own base, added to the predicted base.
                tba = _core_normals(truth_base, truth_faces, "area")
                hs = np.einsum("ij,ij->i", truth - truth_base, tba)
                pb = outputs["none"][1]
                o = pb + hs[:, None] * _core_normals(pb, faces_d, "area")
                on = _core_normals(o, faces_d)[:n_cmp]
                oracle["rms"].append(rms_error(o[:n_cmp], truth[:n_cmp], reference))
                oracle["normal_angle"].append(float(np.mean(_angles(on, tn))))
                oracle["local_normal_angle"].append(float(np.mean(local_normal_angles(on, pbn, tn, tbn))))
            else:
                oracle = None
            for m in modes:
                base, p = outputs[m]
                if m == mode:
                    preds.append(transforms[h].inverse().apply(p))
                    base_rms.append(rms_error(base, aligned[h], reference))
                # Angles: the prediction's normals on its own (detailed) mesh, the truth's on its own.
                pn = _core_normals(p, faces_d)[:n_cmp]
                ang = _angles(pn, tn)
                e = per_mode.setdefault(m, {"rms": [], "normal_angle": [], "local_normal_angle": []})
                e["rms"].append(rms_error(p[:n_cmp], truth[:n_cmp], reference))
                e["normal_angle"].append(float(np.mean(ang)))
                e["local_normal_angle"].append(float(np.mean(local_normal_angles(pn, pbn, tn, tbn))))
            t1 = time.perf_counter()
            model.synthesize_detailed(c, mode)
            synth_ms.append(1e3 * (time.perf_counter() - t1))
            frames.append(h)
        if progress is not None:
            progress(k + 1, len(folds))
    order = np.argsort(frames)
    info = model.detail_info
    return DetailCrossvalResult(
        method=method,
        mode=mode,
        frames=np.asarray(frames)[order],
        vertices=np.stack(preds)[order],
        faces=np.asarray(faces_d),
        base_rms=np.asarray(base_rms)[order],
        modes={m: {k: np.asarray(v[k])[order] for k in v} for m, v in per_mode.items()},
        compared_vertices=int(compared),
        detail_info={"levels": info["levels"], "source": info["source"], "smoothing": info["smoothing"],
                     "bytes_per_vertex": info["bytes_per_vertex"], "shrinkage": info["shrinkage"],
                     "ray_fallbacks": info["fallbacks"], "rays": info["rays"]},
        train_seconds=train_s,
        synth_ms=synth_ms,
        n_bones=model.n_bones,
        options=dict(model.options, beta=model.beta),
        oracle=None if oracle is None else {k: np.asarray(v)[order] for k, v in oracle.items()},
    )


def _angles(a, b) -> np.ndarray:
    """Degrees between the rows of two unit-normal arrays (atan2: accurate near 0°)."""
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.einsum("ij,ij->i", a, b)))
