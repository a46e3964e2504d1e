"""The deformation model: train from example poses, synthesise from control points.

A thin Python face over the Rust core's ``Model`` (``sparsedeform._core.Model``): it accepts
example sets, paths and arrays, aligns the examples rigidly to the reference pose, and saves
models atomically in the versioned binary format that the viewer reads too.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional, Union

import numpy as np

from . import _core
from .errors import FormatError, InputError
from .formats import ExampleSet, _as_indices, atomic_write, load_controls, load_examples
from .geometry import align_frames

__all__ = ["Model", "METHODS", "DEFAULT_METHOD", "DETAIL_MODES"]

from .details import DETAIL_MODES, DEFAULT_DETAIL_MODE, check_detail_mode, resolve_details  # noqa: E402

#: Every method name `Model.fit` accepts: the paper's, its ablations and two baselines.
METHODS: tuple[str, ...] = tuple(_core.METHODS)
#: The best method on our data sets (see the README's table): bone rotations local in
#: geometry space (§6.1.1) with stretch-aware edges in the translation solve.
DEFAULT_METHOD = "geometry-stretch"


class Model:
    """A trained model. Create with :meth:`fit` or :meth:`load`.

    The model lives in the frame of its reference example (the rest pose): control
    positions given to :meth:`synthesize` are in that frame.
    """

    def __init__(self, core: "_core.Model") -> None:
        self._m = core

    # ------------------------------------------------------------------ training
    @classmethod
    def fit(
        cls,
        examples: Union[ExampleSet, str, os.PathLike, np.ndarray],
        faces=None,
        controls=None,
        *,
        method: Optional[str] = None,
        bones: Optional[int] = None,
        kc: int = 7,
        kp: int = 7,
        beta: float = 3.0,
        max_influences: int = 4,
        reference: int = 0,
        align: bool = True,
        refits: int = 1,
        sigma_scale: float = 1.0,
        translation_prior: float = 0.0,
        kcca_regularization: float = 1e-3,
        kcca_width: float = 2.0,
        details=None,
        detail_faces=None,
        subdivisions: int = 1,
        smoothing: int = 10,
        smoothing_lambda: float = 0.5,
        smoothing_mu: float = -0.53,
        detail_kcca_regularization: float = 1e-3,
        detail_kcca_width: float = 2.0,
        max_ray_distance: float = 0.05,
        detail_shrinkage: bool = True,
        smoothing_normal_only: bool = True,
    ) -> "Model":
        """Train a model.

        Parameters
        ----------
        examples : ExampleSet, path, or (F, V, 3) array
            Registered example poses of one topology.
        faces : (T, 3) int, optional
            Needed when ``examples`` is an array.
        controls : (K,) int, path, or None
            Control vertex indices, or a control-point file; default: the example set's.
        method : str, optional
            One of :data:`METHODS`; default :data:`DEFAULT_METHOD`.
        bones : int, optional
            Abstract bone count; default ``clamp(T / 40, 50, 1500)``.
        kc, kp : int
            Control points per bone (§6.1.1) and neighbouring poses per local model (§6.1.2).
        beta : float
            Weight of the control term of the Poisson translation solve (3 for keyframes).
        max_influences : int
            Skinning influences per vertex, 1..8.
        reference : int
            The example that is the rest pose.
        align : bool
            Rigidly align every example to the reference first (Kabsch over all vertices);
            detail meshes get the same transform as their example.
        details : None, "smooth", ExampleSet, path, (F, V', 3) array or list of (V', 3) arrays
            The fine-scale layer (§5, §6.2): ``"smooth"`` takes the detail from the examples
            themselves (the bones are then trained on the smoothed examples); otherwise one
            high-res mesh per example, in its example's frame, of any topology (arrays need
            ``detail_faces``). See :mod:`sparsedeform.details`.
        subdivisions : int
            Loop levels of the detailed mesh over the base, 0..2.
        smoothing, smoothing_lambda, smoothing_mu
            Taubin λ|μ iterations (the strength) and steps of the ``"smooth"`` source.
        smoothing_normal_only
            Smooth along the vertex normals only, neighbours weighted by inverse edge length,
            the boundary and the vertices of edges over 10 median edge lengths fixed (default),
            so the detail the smoothing removes is a normal displacement; False: classic
            Taubin steps.
        detail_kcca_regularization, detail_kcca_width
            Kernel CCA options of the per-vertex displacement models.
        max_ray_distance
            Longest displacement ray, as a fraction of the example's largest bounding-box side.
        detail_shrinkage
            Shrink the regressed displacement deviations toward the mean detail by the factor
            that minimises the leave-one-out error on the training examples (ours; False is the
            paper's plain regression).
        """
        ex = _as_example_set(examples, faces)
        idx = resolve_controls(ex, controls)
        method = DEFAULT_METHOD if method is None else str(method)
        if method not in METHODS:
            raise InputError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
        if not 0 <= reference < ex.n_frames:
            raise InputError(f"reference example {reference} is out of range (there are {ex.n_frames})")
        vertices = align_frames(ex.vertices, reference)[0] if align else ex.vertices
        for name, value, lo in (("kc", kc, 1), ("kp", kp, 1), ("max_influences", max_influences, 1), ("refits", refits, 0)):
            if not isinstance(value, (int, np.integer)) or value < lo:
                raise InputError(f"{name} must be an integer >= {lo}, got {value!r}")
        if bones is not None and (isinstance(bones, bool) or not isinstance(bones, (int, np.integer)) or bones < 1):
            raise InputError(f"bones must be a positive integer, got {bones!r}")
        options = {"method": method, "n_bones": None if bones is None else int(bones), "kc": int(kc), "kp": int(kp),
                   "beta": float(beta), "max_influences": int(max_influences), "refits": int(refits),
                   "sigma_scale": float(sigma_scale), "translation_prior": float(translation_prior),
                   "kcca_regularization": float(kcca_regularization), "kcca_width": float(kcca_width)}
        verts = np.ascontiguousarray(vertices, dtype=np.float64)
        tris = np.ascontiguousarray(ex.faces, dtype=np.int64)
        controls = [int(i) for i in idx]
        source = resolve_details(details, ex.n_frames, detail_faces)
        if source is not None:
            if isinstance(subdivisions, bool) or not isinstance(subdivisions, (int, np.integer)) or not 0 <= subdivisions <= 2:
                raise InputError(f"subdivisions must be an integer in 0..2, got {subdivisions!r}")
            if isinstance(smoothing, bool) or not isinstance(smoothing, (int, np.integer)) or smoothing < 0:
                raise InputError(f"smoothing must be a non-negative integer (Taubin iterations), got {smoothing!r}")
            meshes_v = meshes_f = None
            if source != "smooth":
                transforms = align_frames(ex.vertices, reference)[1] if align else None
                meshes_v = [np.ascontiguousarray(t.apply(v) if transforms else v, dtype=np.float64)
                            for t, v in zip(transforms or [None] * len(source), source.vertices)]
                meshes_f = source.faces
            fine = {"levels": int(subdivisions), "smooth_iterations": int(smoothing),
                    "smooth_lambda": float(smoothing_lambda), "smooth_mu": float(smoothing_mu),
                    "smooth_normal_only": bool(smoothing_normal_only),
                    "detail_kcca_regularization": float(detail_kcca_regularization),
                    "detail_kcca_width": float(detail_kcca_width), "max_ray_distance": float(max_ray_distance),
                    "shrinkage": bool(detail_shrinkage)}
            core = _core.Model.fit_detailed(verts, tris, controls, int(reference), options, fine, meshes_v, meshes_f)
            return cls(core)
        core = _core.Model.fit(verts, tris, controls, int(reference), options)
        return cls(core)

    # ------------------------------------------------------------------ synthesis
    def synthesize(self, controls, details: bool = False, mode: str = DEFAULT_DETAIL_MODE, out: Optional[np.ndarray] = None) -> np.ndarray:
        """Vertices for control positions: (K, 3) -> (V, 3), or a batch (F, K, 3) -> (F, V, 3).

        With ``details=True`` (a model trained with details) the detailed mesh instead:
        (K, 3) -> (V', 3) or (F, K, 3) -> (F, V', 3), faces :attr:`detailed_faces`, with the
        displacements of ``mode`` (one of :data:`DETAIL_MODES`, default ``predicted``).

        ``out``: for one frame, a C-contiguous float64 array of the result's shape to write
        into and return, so an animation loop allocates nothing per frame (a new array costs
        the zeroing of its memory, about 0.2 ms for a 200K-vertex frame). If the synthesis
        fails, ``out``'s contents are unspecified.
        """
        from .formats import as_real

        c = as_real(controls, "controls")
        if details:
            self._require_details()
            check_detail_mode(mode)
        if out is not None:
            if c.ndim != 2:
                raise InputError(f"out is for one frame: controls must have shape (K, 3), got {c.shape}")
            # The shape is checked by the core, which knows the vertex counts.
            if not isinstance(out, np.ndarray) or out.dtype != np.float64 or out.ndim != 2 \
                    or not out.flags.c_contiguous or not out.flags.writeable:
                got = f"{'' if out.flags.writeable else 'read-only '}{out.dtype} {out.shape}" if isinstance(out, np.ndarray) else type(out).__name__
                raise InputError(f"out must be a writeable C-contiguous float64 array of shape (N, 3), got {got}")
            c = np.ascontiguousarray(c)
            if details:
                self._m.synthesize_detailed_out(c, mode, out)
            else:
                self._m.synthesize_out(c, out)
            return out
        if details:
            if c.ndim == 2:
                return self._m.synthesize_detailed(np.ascontiguousarray(c), mode)[1]
            if c.ndim == 3:
                return self._m.synthesize_detailed_batch(np.ascontiguousarray(c), mode)
            raise InputError(f"controls must have shape (K, 3) or (F, K, 3), got {c.shape}")
        if c.ndim == 2:
            return self._m.synthesize(np.ascontiguousarray(c))
        if c.ndim == 3:
            return self._m.synthesize_batch(np.ascontiguousarray(c))
        raise InputError(f"controls must have shape (K, 3) or (F, K, 3), got {c.shape}")

    def synthesize_timed(self, controls) -> tuple[np.ndarray, dict]:
        """One frame (K, 3) with the seconds spent in each stage."""
        return self._m.synthesize_timed(np.ascontiguousarray(controls, dtype=np.float64))

    def synthesize_detailed(self, controls, mode: str = DEFAULT_DETAIL_MODE) -> tuple[np.ndarray, np.ndarray]:
        """One frame (K, 3) -> (base (V, 3), detailed (V', 3))."""
        self._require_details()
        return self._m.synthesize_detailed(np.ascontiguousarray(controls, dtype=np.float64), check_detail_mode(mode))

    def synthesize_detailed_timed(self, controls, mode: str = DEFAULT_DETAIL_MODE) -> tuple[np.ndarray, np.ndarray, dict]:
        """One detailed frame with the seconds of every stage (the large-scale ones and
        ``subdivide``, ``normals_displace``: the normals and displacements are one pass)."""
        self._require_details()
        return self._m.synthesize_detailed_timed(np.ascontiguousarray(controls, dtype=np.float64),
                                                 check_detail_mode(mode))

    # ------------------------------------------------------------------ rig
    def rig_frames(self, controls, details: Optional[str] = None) -> dict:
        """The rig state of frames, from the core's synthesis (bone methods only).

        ``controls`` (K, 3) or (F, K, 3). Returns a dict with ``rotations`` (F, B, 3, 3) and
        ``translations`` (F, B, 3), every bone's ``pose_from_rest`` (a rest point ``x`` of
        bone ``b`` goes to ``R_b x + t_b``), and with ``details`` (a detail mode name)
        ``detail_weights`` (F, #examples): that mode's blend-shape weights (see
        :meth:`blend_shape_rig`), else None. A single frame (K, 3) gives F = 1.
        """
        c = np.asarray(controls, dtype=np.float64)
        if c.ndim == 2:
            c = c[None]
        if c.ndim != 3:
            raise InputError(f"controls must have shape (K, 3) or (F, K, 3), got {c.shape}")
        if details is not None:
            self._require_details()
            check_detail_mode(details)
        r, t, w = self._m.rig_frames(np.ascontiguousarray(c), details)
        return {"rotations": r, "translations": t, "detail_weights": w}

    def blend_shape_rig(self, mode: str = DEFAULT_DETAIL_MODE, max_influences: Optional[int] = None) -> dict:
        """The detailed mesh as an engine rig (blend shapes before skinning).

        A dict: ``rest`` (V', 3) the subdivided rest with the mean detail, ``normals``
        (V', 3), ``faces`` (T', 3), ``bones`` (V', M) int64 padded with -1 and ``weights``
        (V', M): the subdivided skinning weights cut to ``max_influences`` (default the
        model's; more than 8 only to measure the cut) and renormalised, ``max_cut_weight`` (the largest weight share the cut
        removed from one vertex), ``targets`` (#examples, V', 3): one blend-shape offset per
        training example, weighted per frame by :meth:`rig_frames`' ``detail_weights``.
        """
        self._require_details()
        check_detail_mode(mode)
        if max_influences is not None and (isinstance(max_influences, bool) or not isinstance(max_influences, (int, np.integer)) or max_influences < 1):
            raise InputError(f"max_influences must be a positive integer, got {max_influences!r}")
        return self._m.blend_shape_rig(mode, None if max_influences is None else int(max_influences))

    def export(self, path, track=None, **options):
        """Write the model as a skinned rig: glTF 2.0 (``.glb``/``.gltf``) or USD
        (``.usd``/``.usda``/``.usdc``); see :func:`sparsedeform.export.export`."""
        from .export import export

        return export(self, path, track, **options)

    def _require_details(self) -> None:
        if not self._m.has_details:
            raise InputError("this model has no detail layer; train it with details=... "
                             "(or --details on the command line)")

    # ------------------------------------------------------------------ files
    def to_bytes(self) -> bytes:
        """The model in its file format (what :meth:`save` writes)."""
        return self._m.to_bytes()

    @classmethod
    def from_bytes(cls, data: bytes) -> "Model":
        """A model from :meth:`to_bytes` output; FormatError for anything else."""
        return cls(_core.Model.from_bytes(bytes(data)))

    def save(self, path) -> None:
        """Write the model (versioned binary format, no pickle) atomically."""
        data = self.to_bytes()
        with atomic_write(path) as tmp:
            Path(tmp).write_bytes(data)

    @classmethod
    def load(cls, path) -> "Model":
        """Read a model written by :meth:`save`; FormatError for anything else."""
        from .formats import read_file_bytes

        p = Path(path)
        data = read_file_bytes(p, "model file")
        try:
            return cls.from_bytes(data)
        except FormatError as e:
            raise FormatError(f"{p}: {e}") from None

    # ------------------------------------------------------------------ properties
    @property
    def method(self) -> str:
        """The training method, one of :data:`METHODS`."""
        return self._m.method

    @property
    def n_bones(self) -> int:
        """Abstract bones (0 for the vertex baselines)."""
        return self._m.n_bones

    @property
    def n_examples(self) -> int:
        """Example poses the model was trained on."""
        return self._m.n_examples

    @property
    def beta(self) -> float:
        """The Poisson solve's control weight (normalised; see :meth:`with_beta`)."""
        return self._m.beta

    @property
    def options(self) -> dict:
        """The training options, as a dict."""
        return dict(self._m.options)

    @property
    def rest(self) -> np.ndarray:
        """(V, 3) the rest pose (reference example, in its own frame)."""
        return self._m.rest

    @property
    def faces(self) -> np.ndarray:
        """(T, 3) triangles of the rest mesh and of every synthesised pose."""
        return self._m.faces

    @property
    def controls(self) -> np.ndarray:
        """(K,) control vertex indices."""
        return self._m.controls

    @property
    def face_bone(self) -> Optional[np.ndarray]:
        """(T,) bone of each triangle (None for the baselines)."""
        return self._m.face_bone

    @property
    def lbs_errors(self) -> Optional[np.ndarray]:
        """LBS fitting error of each training example, reference first (Table 2 units)."""
        return self._m.lbs_errors

    @property
    def weights(self) -> Optional[tuple[np.ndarray, np.ndarray]]:
        """Skinning weights as (bones (V, M) with -1 padding, weights (V, M))."""
        return self._m.weights

    @property
    def bone_inputs(self) -> Optional[list[list[int]]]:
        """Each bone's control-point slots (its geometry-local set)."""
        return self._m.bone_inputs

    # ------------------------------------------------------------------ driving (§8)
    def with_beta(self, beta: float) -> "Model":
        """A copy that follows the controls with another weight ``β`` (no retraining).

        Only the Poisson translation solve is factorised again; the paper uses 3.0 for
        keyframes and 0.3 for motion capture (Fig. 11).
        """
        if isinstance(beta, bool) or not isinstance(beta, (int, float, np.floating, np.integer)):
            raise InputError(f"beta must be a number, got {beta!r}")
        return Model(self._m.with_beta(float(beta)))

    @property
    def example_controls(self) -> Optional[np.ndarray]:
        """(F, K, 3) the training examples' control positions (reference first), or None
        when the model does not store them all (a control that is the input of no bone)."""
        return self._m.example_controls

    def animate(self, track, *, ik=None, capture=None, progress=None, ik_damping: float = 0.02,
                ik_method=None):
        """Mesh frames driven by a track: keyframes, motion capture or end-effector IK.

        Parameters
        ----------
        track : Track or path
            ``.npz``/``.csv``/``.c3d`` (see :mod:`sparsedeform.tracks`).
        ik : Skeleton or path, optional
            A skeleton (or skeleton file, whose rest pose is this model's): the track's
            end-effector columns drive the IK, which gives all K controls.
        capture : CaptureSettings or True, optional
            Capture treatment: lower ``β``, rigid alignment, filling of missing markers,
            zero-phase filtering (see :class:`sparsedeform.animation.CaptureSettings`).
        progress : callable (done, total), optional
        ik_damping : float
            The IK's damping, a fraction of the skeleton's bounding box (default 0.02).
        ik_method : {"prior", "prior_start", "dls"}, optional
            The IK method (see :meth:`Skeleton.solve_ik`); default the pose prior from this
            model's examples.

        Returns
        -------
        Animation
            ``vertices`` (F, V, 3), the driving ``controls``, the filled frames and more.
        """
        from .animation import animate
        from .skeleton import Skeleton
        from .tracks import load

        source = str(track) if isinstance(track, (str, os.PathLike)) else "track"
        if isinstance(track, (str, os.PathLike)):
            track = load(track)
        if isinstance(ik, (str, os.PathLike)):
            ik = Skeleton.load(ik, self)
        return animate(self, track, ik=ik, capture=capture, progress=progress, source=source, ik_damping=ik_damping,
                       ik_method=ik_method)
    @property
    def has_details(self) -> bool:
        """Whether the model has a fine-scale (detail) layer."""
        return self._m.has_details

    @property
    def detail_levels(self) -> Optional[int]:
        """Loop levels of the detailed mesh over the base, or None without details."""
        info = self._m.detail_info
        return None if info is None else int(info["levels"])

    @property
    def detailed_faces(self) -> Optional[np.ndarray]:
        """(T', 3) triangles of the detailed mesh, or None without details."""
        return self._m.detailed_faces

    @property
    def detail_info(self) -> Optional[dict]:
        """The detail layer: ``levels``, ``detailed_vertices``, ``bytes_per_vertex``, ``source``
        (``smooth`` or ``meshes``), ``smoothing``, ``direct`` (examples measured by direct
        difference), ``rays`` and ``fallbacks`` (nearest-point fallbacks), ``cascaded``,
        ``shrinkage`` (the leave-one-out shrinkage of the predicted and cascaded modes)."""
        info = self._m.detail_info
        return None if info is None else dict(info)

    def __repr__(self) -> str:
        return (f"Model(method={self.method!r}, vertices={len(self.rest)}, bones={self.n_bones}, "
                f"controls={len(self.controls)}, examples={self.n_examples})")


def _as_example_set(examples, faces) -> ExampleSet:
    if isinstance(examples, ExampleSet):
        return examples
    if isinstance(examples, (str, os.PathLike)):
        return load_examples(examples)
    if faces is None:
        raise InputError("faces are required when examples are given as an array")
    return ExampleSet(np.asarray(examples, dtype=np.float64), faces)


def resolve_controls(ex: ExampleSet, controls) -> np.ndarray:
    """Control indices (K,) from an array, a control file, another example set, or ``ex``'s own."""
    if controls is None:
        if ex.controls is None:
            raise InputError(f"{ex.source}: no control points given and the example set has none")
        return ex.controls
    if isinstance(controls, (str, os.PathLike)):
        return load_controls(controls, ex.n_vertices)[0]
    if isinstance(controls, ExampleSet):
        return resolve_controls(controls, None)
    return _as_indices(controls, ex.n_vertices, "controls")
