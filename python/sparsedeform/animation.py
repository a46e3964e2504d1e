"""Driving a model over time: keyframed tracks, motion capture and end-effector IK (§8).

:func:`animate` turns a track into mesh frames. In order, per frame:

1. **Markers to controls** (capture with a :class:`~sparsedeform.tracks.MarkerMapping`): the
   mapped track columns become the K control points, the alignment columns are kept apart.
2. **Rigid alignment** (capture): Kabsch (the core's, :func:`sparsedeform.rigid_align`) from
   the visible alignment markers (>= 3) onto their rest-frame positions; a frame with fewer
   visible reuses the nearest aligned frame's transform.
3. **Missing markers** (capture): controls whose ``visible`` flag is false are filled, never
   dropped: the visible controls are matched by an affine, ridge-damped blend of the model's
   training control vectors (each rigidly fitted to the visible ones first) and the blend
   gives the missing ones; the residual the marker had when last seen is carried on, fading,
   so there is no jump when it disappears or comes back. The filled frames are reported.
   Lost alignment markers that drive controls are then estimated from the fill and the
   alignment redone, so the rigid transform does not jump with the subset of markers seen.
4. **Temporal filtering** (capture, optional): a zero-phase (forward-backward) Butterworth
   low-pass, so it removes jitter without lagging the motion.
5. **IK** (with a skeleton): only the end-effector columns are read (a track may also hold just
   those); damped least squares gives all K controls, each frame starting from the previous.
6. **Synthesis** in chunks, with a progress callback; capture uses a model with a lower ``β``
   (:meth:`Model.with_beta`; the paper's Fig. 11: 3.0 for keyframes, 0.3 for capture).
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Optional, Union

import numpy as np

from .errors import InputError, NumericalError
from .formats import Track
from .geometry import rigid_align
from .skeleton import Skeleton
from .tracks import MarkerMapping

__all__ = ["CaptureSettings", "Animation", "DrivenControls", "animate", "drive", "KEYFRAME_BETA", "CAPTURE_BETA"]

#: The paper's control weights (Fig. 11): keyframes follow the controls closely, captured
#: markers (noisy, misplaced, from another subject) more loosely.
KEYFRAME_BETA = 3.0
CAPTURE_BETA = 0.3

Progress = Callable[[int, int], None]


@dataclasses.dataclass(frozen=True)
class CaptureSettings:
    """How :func:`animate` treats captured markers (``--mode capture``).

    Attributes
    ----------
    beta : float or None
        The Poisson control weight for capture (default :data:`CAPTURE_BETA`); None keeps the
        model's.
    mapping : MarkerMapping, optional
        Marker labels to controls, and the alignment markers; without it the track's columns
        are the controls in order and no rigid alignment is done.
    fill : bool
        Fill controls whose marker is not visible (else such a frame is an error).
    filter_hz : float or None
        Cut-off of the zero-phase low-pass (default 8 Hz); None or 0: no filtering.
    fill_damping : float
        Ridge weight of the blend that fills missing markers (relative to the data term).
    fill_fade_s : float
        Time constant (seconds) with which a missing marker's last residual fades.
    """

    beta: Optional[float] = CAPTURE_BETA
    mapping: Optional[MarkerMapping] = None
    fill: bool = True
    filter_hz: Optional[float] = 8.0
    fill_damping: float = 1e-2
    fill_fade_s: float = 0.5

    def __post_init__(self) -> None:
        if self.beta is not None and not (np.isfinite(self.beta) and self.beta > 0):
            raise InputError(f"capture beta must be finite and positive, got {self.beta!r}")
        if self.filter_hz is not None and not (np.isfinite(self.filter_hz) and self.filter_hz >= 0):
            raise InputError(f"capture filter_hz must be finite and >= 0, got {self.filter_hz!r}")
        if not (np.isfinite(self.fill_damping) and self.fill_damping > 0):
            raise InputError(f"capture fill_damping must be finite and positive, got {self.fill_damping!r}")
        if not (np.isfinite(self.fill_fade_s) and self.fill_fade_s > 0):
            raise InputError(f"capture fill_fade_s must be finite and positive, got {self.fill_fade_s!r}")


@dataclasses.dataclass
class Animation:
    """Mesh frames of :func:`animate` and what was done to get them.

    Attributes
    ----------
    vertices : (F, V, 3) float64
    faces : (T, 3) int
    controls : (F, K, 3) float64
        The control positions that drove the model (aligned, filled, filtered, IK-solved).
    fps : float
    filled_frames : (F',) int
        Frames in which some control was filled (its marker not visible).
    filled : (F, K) bool
        Which control was filled in which frame.
    unaligned_frames : (F'',) int
        Frames with fewer than 3 visible alignment markers (a neighbour's transform used).
    ik_max_error : (F,) float or None
        Per frame the largest end-effector distance from its target (with IK).
    vertices_high : (F, V', 3) float64 or None
        The detailed frames (a model with a detail layer), else None.
    faces_high : (T', 3) or None
        Their triangles (``model.detailed_faces``).
    """

    vertices: np.ndarray
    faces: np.ndarray
    controls: np.ndarray
    fps: float
    filled_frames: np.ndarray
    filled: np.ndarray
    unaligned_frames: np.ndarray
    ik_max_error: Optional[np.ndarray] = None
    vertices_high: Optional[np.ndarray] = None
    faces_high: Optional[np.ndarray] = None

    @property
    def n_frames(self) -> int:
        """F, the number of frames."""
        return len(self.vertices)


@dataclasses.dataclass
class DrivenControls:
    """Steps 1-5 of :func:`animate`: the control positions a track drives, before synthesis.

    Attributes
    ----------
    controls : (F, K, 3) float64
    model : Model
        The model to synthesise them with (capture: a copy with the capture ``β``).
    fps : float
    filled : (F, K) bool
    unaligned_frames : (F'',) int
    ik_max_error : (F,) float or None
    """

    controls: np.ndarray
    model: object
    fps: float
    filled: np.ndarray
    unaligned_frames: np.ndarray
    ik_max_error: Optional[np.ndarray] = None


def animate(model, track: Track, *, ik: Optional[Skeleton] = None,
            capture: Union[CaptureSettings, bool, None] = None, progress: Optional[Progress] = None,
            chunk: int = 16, source: str = "track", ik_damping: float = 0.02,
            ik_method: Optional[str] = None) -> Animation:
    """Mesh frames of ``model`` driven by ``track``; see the module docstring for the steps.

    Parameters
    ----------
    model : Model
    track : Track
        In the model's rest frame, unless the capture mapping names alignment markers. Without
        ``ik`` it has K points (or the mapping's labels); with ``ik`` K points (only the end
        effectors' columns are read) or just the E end effectors.
    ik : Skeleton, optional
        Solve the internal controls from the end effectors.
    capture : CaptureSettings, True or None
        Capture treatment (True: the defaults); None: keyframe input, every point needed must
        be visible and the model's own ``β`` is used.
    progress : callable (done, total), optional
        Called after each chunk of synthesised frames.
    ik_damping : float
        The DLS damping, a fraction of the skeleton's scale (see :meth:`Skeleton.solve_ik`).
    ik_method : {"prior", "prior_start", "dls"}, optional
        See :meth:`Skeleton.solve_ik`; default: the pose prior when the skeleton has one.
    """
    if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
        raise InputError(f"chunk must be a positive integer, got {chunk!r}")
    d = drive(model, track, ik=ik, capture=capture, source=source, ik_damping=ik_damping, ik_method=ik_method)
    points, filled = d.controls, d.filled
    vertices, vertices_high = _synthesize(d.model, points, progress, chunk)
    return Animation(vertices=vertices, faces=np.asarray(model.faces), controls=points, fps=track.fps,
                     filled_frames=np.flatnonzero(filled.any(axis=1)), filled=filled,
                     unaligned_frames=d.unaligned_frames, ik_max_error=d.ik_max_error, vertices_high=vertices_high,
                     faces_high=None if vertices_high is None else model.detailed_faces)


def drive(model, track: Track, *, ik: Optional[Skeleton] = None,
          capture: Union[CaptureSettings, bool, None] = None, source: str = "track",
          ik_damping: float = 0.02, ik_method: Optional[str] = None) -> DrivenControls:
    """Steps 1-5 of :func:`animate` (same arguments): the controls ``track`` drives and the
    model (capture ``β``) to synthesise them with; the exporters use it for rig frames."""
    if capture is True:
        capture = CaptureSettings()
    elif capture is False:
        capture = None
    if capture is not None and not isinstance(capture, CaptureSettings):
        raise InputError(f"capture must be CaptureSettings, True or None, got {type(capture).__name__}")
    if not isinstance(track, Track):
        raise InputError(f"{source}: expected a Track, got {type(track).__name__}")
    k = len(model.controls)
    rest_controls = np.asarray(model.rest)[np.asarray(model.controls)]
    if ik is not None and ik.n_controls != k:
        raise InputError(f"the skeleton has {ik.n_controls} control points, the model {k}")
    mapping = capture.mapping if capture is not None else None
    driven = _driven_columns(k, ik)

    # 1. the points the track provides, as (F, P, 3) with visibility, P = K or E
    if mapping is not None:
        if len(mapping.controls) != k:
            raise InputError(f"the marker mapping names {len(mapping.controls)} control markers, the model has {k} controls")
        cols = mapping.columns(track.labels, mapping.controls, source)
        points, visible = track.positions[:, cols], track.visible[:, cols]
    elif track.n_points == k:
        points, visible = track.positions, track.visible
    elif ik is not None and track.n_points == len(ik.end_effectors):
        points = np.full((track.n_frames, k, 3), np.nan)
        visible = np.zeros((track.n_frames, k), dtype=bool)
        points[:, ik.end_effectors] = track.positions
        visible[:, ik.end_effectors] = track.visible
    else:
        want = f"{k}" + (f" or the skeleton's {len(ik.end_effectors)} end effectors" if ik is not None else "")
        raise InputError(f"{source}: the track has {track.n_points} points per frame, the model needs {want}")
    points = np.where(visible[..., None], points, np.nan)

    # 2. rigid alignment to the model's frame
    unaligned = np.zeros(0, dtype=np.int64)
    raw = points
    alignment = None
    if mapping is not None and mapping.alignment:
        acols = mapping.columns(track.labels, mapping.alignment, source)
        alignment = (track.positions[:, acols], track.visible[:, acols], mapping.reference_positions(rest_controls))
        points, unaligned, transforms = _align(raw, *alignment)

    # 3. missing markers
    missing = ~visible[:, driven]
    if missing.any():
        if capture is None or not capture.fill:
            frames = np.flatnonzero(missing.any(axis=1))
            shown = ", ".join(str(int(f)) for f in frames[:8]) + (", ..." if frames.size > 8 else "")
            raise InputError(f"{source}: driven points are not visible in {frames.size} of {track.n_frames} "
                             f"frames ({shown}); use capture mode (--mode capture) to fill them")
        examples = _example_controls(model, rest_controls)[:, driven]
        fade = float(np.exp(-1.0 / (capture.fill_fade_s * track.fps)))
        filled_points = _fill(points[:, driven], missing, examples, capture.fill_damping, fade)
        if alignment is not None:
            # Kabsch over a changing subset of markers that are not quite rigid jumps with
            # the subset: redo the alignment with the lost alignment markers estimated (the
            # filled controls mapped back to the capture's frame), then fill again.
            estimated = _estimate_alignment_markers(alignment, transforms, filled_points, mapping, driven)
            if estimated is not None:
                points, _, transforms = _align(raw, *estimated)
                filled_points = _fill(points[:, driven], missing, examples, capture.fill_damping, fade)
        points[:, driven] = filled_points
    filled = np.zeros((track.n_frames, k), dtype=bool)
    filled[:, driven] = missing

    # 4. zero-phase filtering
    if capture is not None and capture.filter_hz:
        points[:, driven] = _lowpass(points[:, driven], track.fps, capture.filter_hz)

    # 5. IK
    ik_error = None
    if ik is not None:
        sol = ik.solve_ik(points[:, ik.end_effectors], start=rest_controls, damping=ik_damping, method=ik_method)
        points, ik_error = sol.controls, np.asarray(sol.max_error)
    if not np.isfinite(points).all():
        raise NumericalError(f"{source}: non-finite control positions after preparation (a bug)")

    # 6. synthesis
    driver = model if capture is None or capture.beta is None or capture.beta == model.beta else model.with_beta(capture.beta)
    return DrivenControls(controls=points, model=driver, fps=track.fps, filled=filled,
                          unaligned_frames=unaligned, ik_max_error=ik_error)


def _driven_columns(k: int, ik: Optional[Skeleton]) -> np.ndarray:
    """Controls read from the track: all K, or only the end effectors with IK."""
    return np.arange(k) if ik is None else np.asarray(ik.end_effectors)


def _synthesize(model, controls: np.ndarray, progress: Optional[Progress], chunk: int):
    """(vertices (F, V, 3), vertices_high or None), in chunks of frames."""
    n = len(controls)
    out = []
    for start in range(0, n, chunk):
        out.append(model.synthesize(controls[start:start + chunk]))
        if progress is not None:
            progress(min(start + chunk, n), n)
    vertices = np.concatenate(out)
    return vertices, _detail_frames(model, controls, vertices)


def _detail_frames(model, controls: np.ndarray, vertices: np.ndarray) -> Optional[np.ndarray]:
    """The detailed frames (F, V', 3) with the predicted displacements (Eq. 4), or None for a
    model without a detail layer; :func:`animate` / ``sparsedeform animate`` carry them as
    ``vertices_high`` (faces: ``model.detailed_faces``)."""
    if model.has_details:
        return np.asarray(model.synthesize(controls, details=True))
    return None


def _align(points: np.ndarray, markers: np.ndarray, visible: np.ndarray, reference: np.ndarray):
    """Per frame, Kabsch from the visible alignment markers onto ``reference``; apply it to ``points``.

    Returns the aligned points, the frames that had fewer than 3 usable markers (they get the
    transform of the nearest frame that had them) and the transform used in each frame.
    """
    n = len(points)
    transforms: list = [None] * n
    for f in range(n):
        seen = np.flatnonzero(visible[f])
        if seen.size >= 3:
            try:
                transforms[f] = rigid_align(markers[f, seen], reference[seen])
            except InputError:  # collinear: no rotation from this frame
                transforms[f] = None
    good = np.array([t is not None for t in transforms])
    if not good.any():
        raise InputError("no frame has 3 or more visible, non-collinear alignment markers")
    ok = np.flatnonzero(good)
    out = np.empty_like(points)
    used = []
    for f in range(n):
        t = transforms[f] if good[f] else transforms[ok[np.argmin(np.abs(ok - f))]]
        used.append(t)
        out[f] = t.apply(points[f])  # NaN (invisible) stays NaN
    return out, np.flatnonzero(~good), used


def _estimate_alignment_markers(alignment, transforms, filled: np.ndarray, mapping: MarkerMapping, driven: np.ndarray):
    """The alignment markers with the lost ones that drive a control estimated, or None if none can be.

    ``filled`` (F, D, 3) are the filled driven controls in the model's frame; each lost
    alignment marker that drives control ``driven[d]`` is placed at
    ``transforms[f]⁻¹(filled[f, d])`` in the capture's frame.
    """
    markers, visible, reference = alignment
    slot = {mapping.controls[c]: d for d, c in enumerate(driven)}
    markers, visible = markers.copy(), visible.copy()
    changed = False
    for a, label in enumerate(mapping.alignment):
        lost = np.flatnonzero(~visible[:, a])
        if label not in slot or lost.size == 0:
            continue
        for f in lost:
            markers[f, a] = transforms[f].inverse().apply(filled[f, slot[label]])
        visible[lost, a] = True
        changed = True
    return (markers, visible, reference) if changed else None


def _example_controls(model, rest_controls: np.ndarray) -> np.ndarray:
    """(P, K, 3) training control vectors (or just the rest pose when the model cannot say)."""
    ex = getattr(model, "example_controls", None)
    return ex if ex is not None else rest_controls[None]


def _fill(points: np.ndarray, missing: np.ndarray, examples: np.ndarray, damping: float, fade: float) -> np.ndarray:
    """Fill ``points[f, missing[f]]`` (F, K, 3) from the visible ones and the training examples.

    Per frame: every example is rigidly fitted to the visible controls (translation only with
    fewer than 3), then affine blend weights ``w`` (summing to 1) minimise
    ``|Σ w_l X_l[S] − c[S]|² + damping·s²·|w − 1/P|²`` (``s²`` the visible points' spread), and
    the missing controls are ``Σ w_l X_l[M]`` plus the residual each had when last seen,
    multiplied by ``fade`` per frame since.
    """
    n, k = missing.shape
    out = points.copy()
    residual = np.zeros((k, 3))
    p = len(examples)
    for f in range(n):
        miss = missing[f]
        seen = ~miss
        c = points[f]
        if not seen.any():
            # Nothing seen at all: hold the previous frame (or the mean example).
            out[f] = out[f - 1] if f else examples.mean(axis=0)
            continue
        fitted = np.stack([_fit_example(x, c, seen) for x in examples])  # (P, K, 3)
        a = fitted[:, seen].reshape(p, -1).T  # (3S, P)
        b = c[seen].reshape(-1)
        spread = max(float(np.sum((c[seen] - c[seen].mean(axis=0)) ** 2)), 1e-30)
        w = _affine_ridge(a, b, damping * spread)
        predicted = np.tensordot(w, fitted, axes=1)  # (K, 3)
        residual[seen] = c[seen] - predicted[seen]
        residual[miss] *= fade
        out[f, miss] = predicted[miss] + residual[miss]
    return out


def _fit_example(x: np.ndarray, c: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """Example controls ``x`` (K, 3) moved rigidly onto the visible controls ``c[seen]``."""
    if seen.sum() >= 3:
        try:
            return rigid_align(x[seen], c[seen]).apply(x)
        except InputError:
            pass
    return x + (c[seen].mean(axis=0) - x[seen].mean(axis=0))


def _affine_ridge(a: np.ndarray, b: np.ndarray, lam: float) -> np.ndarray:
    """argmin_w |a w − b|² + lam |w − 1/P|² subject to Σ w = 1 (a KKT solve)."""
    p = a.shape[1]
    kkt = np.zeros((p + 1, p + 1))
    kkt[:p, :p] = a.T @ a + lam * np.eye(p)
    kkt[:p, p] = kkt[p, :p] = 1.0
    rhs = np.concatenate([a.T @ b + lam / p, [1.0]])
    return np.linalg.solve(kkt, rhs)[:p]


def _lowpass(points: np.ndarray, fps: float, cutoff_hz: float) -> np.ndarray:
    """Zero-phase 2nd-order Butterworth low-pass along frames (F, ...); short tracks pass as they are."""
    from scipy.signal import butter, filtfilt

    nyquist = 0.5 * fps
    if cutoff_hz >= nyquist or len(points) <= 9:
        return points
    b, a = butter(2, cutoff_hz / nyquist)
    return filtfilt(b, a, points, axis=0)


#: Output formats of :func:`save_animation`, and the extension each expects.
ANIMATION_FORMATS = {"npz": (".npz",), "obj": (".obj",), "ply": (".ply",), "usd": (".usd", ".usda", ".usdc")}


def animation_format(path, fmt: Optional[str] = None) -> str:
    """The output format for ``path``: ``fmt`` if given (checked against the extension), else by extension."""
    from pathlib import Path

    from .errors import FormatError

    ext = Path(path).suffix.lower()
    if fmt is None:
        for name, exts in ANIMATION_FORMATS.items():
            if ext in exts:
                return name
        raise FormatError(f"{path}: unknown output extension {ext!r} (expected one of "
                          f"{', '.join(e for exts in ANIMATION_FORMATS.values() for e in exts)})")
    if fmt not in ANIMATION_FORMATS:
        raise FormatError(f"unknown output format {fmt!r} (expected {', '.join(ANIMATION_FORMATS)})")
    if ext not in ANIMATION_FORMATS[fmt]:
        raise FormatError(f"{path}: a {fmt} output needs the extension {' or '.join(ANIMATION_FORMATS[fmt])}")
    return fmt


def save_animation(path, animation: Animation, fmt: Optional[str] = None) -> list:
    """Write an :class:`Animation`; returns the paths written.

    ``npz``: ``vertices`` (F × V × 3), ``faces``, ``controls`` (F × K × 3), ``fps``, ``filled``
    (F × K) and, with details, ``vertices_high``; ``obj``/``ply``: one mesh per frame
    (:func:`sparsedeform.save_frames`); ``usd``: one mesh with time-sampled points
    (:func:`sparsedeform.usd.save_usd`, needs ``usd-core``).
    """
    from pathlib import Path

    from .formats import save_mesh_sequence
    from .synthesis import save_frames

    fmt = animation_format(path, fmt)
    if fmt == "npz":
        extra = {"controls": animation.controls, "fps": np.float64(animation.fps), "filled": animation.filled}
        if animation.vertices_high is not None:
            extra["vertices_high"] = animation.vertices_high
            if animation.faces_high is not None:
                extra["faces_high"] = animation.faces_high
        save_mesh_sequence(path, animation.vertices, animation.faces, **extra)
        return [Path(path)]
    if fmt == "usd":
        from .usd import save_usd

        save_usd(path, animation.vertices, animation.faces, animation.fps)
        return [Path(path)]
    return save_frames(path, animation.vertices, animation.faces)
