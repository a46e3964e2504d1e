"""End-effector IK over the control points: a skeleton file and damped least squares (§8).

The skeleton file (``skeleton.json``, as the demo hand writes it) is JSON::

    {"format": "sparsedeform-skeleton", "version": 1,
     "labels": [K control labels],
     "joints": [{"name": "palm_root", "control": 0, "parent": null, "type": "ball"}, ...],
     "end_effectors": [control indices]}

``parent`` is an index into ``joints``; every joint is a ball-and-socket (3-DoF) joint. The
rest positions (and so the bone lengths) are the model's rest control positions. The solver
is the core's (``crates/sparsedeform/src/ik.rs``): Buss & Kim's damped least squares, and,
when the skeleton knows the training examples' controls (a Model gives them), the pose prior
of ``crates/sparsedeform/src/pose_prior.rs``: every internal control regressed from the end
effectors of its own chain, relative to the first end effector (``IK_METHODS``).

:func:`suggest_skeleton` builds a skeleton for any model from its control points and chosen
end effectors (a minimum spanning tree by edge-path or Euclidean distance, rooted at the first
effector); :func:`save_skeleton` writes the file.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Optional, Sequence, Union

import numpy as np

from . import _core
from .errors import FormatError, InputError

__all__ = ["Skeleton", "IkResult", "load_skeleton", "suggest_skeleton", "save_skeleton", "IK_METHODS"]

#: The IK methods: ``"prior"`` (the pose prior places the internal controls; the default when
#: the skeleton has examples), ``"prior_start"`` (damped least squares started from the prior's
#: pose) and ``"dls"`` (the paper's plain damped least squares from the start pose).
IK_METHODS = ("prior", "prior_start", "dls")

PathLike = Union[str, "os.PathLike[str]"]

def _unserialisable(x):
    raise TypeError(f"Object of type {type(x).__name__} is not JSON serializable")


#: The skeleton file's ``format`` value (the core's `skeleton_format.rs` checks it on reading).
_FORMAT = "sparsedeform-skeleton"


@dataclasses.dataclass(frozen=True)
class IkResult:
    """What :meth:`Skeleton.solve_ik` found.

    Attributes
    ----------
    controls : (K, 3) or (F, K, 3) float64
        All control positions, end effectors included (at the positions reached).
    iterations : int or (F,) int
        DLS iterations taken.
    max_error : float or (F,) float
        The largest distance of an end effector from its target, in the targets' units.
    """

    controls: np.ndarray
    iterations: Union[int, np.ndarray]
    max_error: Union[float, np.ndarray]


class Skeleton:
    """A ball-joint skeleton over a model's K control points, solved by damped least squares.

    Parameters
    ----------
    joints : list of dict
        ``{"name": str, "control": int, "parent": int or None}`` each.
    end_effectors : list of int
        Control indices the user drives (the targets of :meth:`solve_ik`, in this order).
    rest : (K, 3) array, or a Model
        Rest control positions (a Model gives ``model.rest[model.controls]`` and its
        ``example_controls`` as ``examples``).
    labels : list of K str, optional
    examples : (P, K, 3) array, optional
        The training poses' control positions, for the pose prior (default: the Model's).
    """

    def __init__(self, joints: Sequence[dict], end_effectors: Sequence[int], rest, labels=None, examples=None) -> None:
        if examples is None and hasattr(rest, "example_controls"):
            examples = rest.example_controls
        rest = _rest_controls(rest)
        names, controls, parents = [], [], []
        for i, j in enumerate(joints):
            if not isinstance(j, dict) or "control" not in j:
                raise InputError(f"skeleton joint {i} must be an object with a \"control\"")
            if j.get("type", "ball") != "ball":
                raise InputError(f"skeleton joint {i}: only ball joints are supported, got type {j.get('type')!r}")
            names.append(str(j.get("name", f"joint{i}")))
            controls.append(_index(j["control"], f"joint {i} control"))
            parents.append(None if j.get("parent") is None else _index(j["parent"], f"joint {i} parent"))
        ee = [_index(e, "end effector") for e in end_effectors]
        if labels is not None and len(labels) != len(rest):
            raise InputError(f"skeleton: {len(labels)} labels for {len(rest)} control points")
        if examples is not None:
            examples = np.asarray(examples, dtype=np.float64)
            if examples.ndim != 3 or examples.shape[1:] != rest.shape:
                raise InputError(f"skeleton examples must have shape (P, {len(rest)}, 3), got {examples.shape}")
            examples = np.ascontiguousarray(examples)
        self._s = _core.Skeleton(names, controls, parents, ee, rest, examples)
        self._joints = [{"name": n, "control": c, "parent": p} for n, c, p in zip(names, controls, parents)]
        self._labels = None if labels is None else [str(x) for x in labels]

    # ------------------------------------------------------------------ files
    @classmethod
    def from_dict(cls, data: dict, rest, source: str = "skeleton", examples=None) -> "Skeleton":
        """A skeleton from the JSON object of a skeleton file (see the module docstring)."""
        try:
            # numpy scalars (indices from an array) are written as the numbers they hold
            text = json.dumps(data, default=lambda x: x.item() if isinstance(x, np.generic) else _unserialisable(x))
        except (TypeError, ValueError, RecursionError) as exc:
            raise FormatError(f"{source}: not a skeleton file ({exc})") from None
        return cls._from_bytes(text.encode(), rest, source, examples)

    @classmethod
    def load(cls, path: PathLike, rest, examples=None) -> "Skeleton":
        """Read a skeleton file; ``rest``: the (K, 3) rest controls or the Model it drives
        (which also gives the examples of the pose prior).

        The file is parsed and validated by the core (``skeleton_format.rs``), the same
        definition the viewer uses, so both accept exactly the same files.
        """
        from .formats import read_file_bytes

        p = Path(path)
        return cls._from_bytes(read_file_bytes(p, "skeleton file"), rest, str(p), examples)

    @classmethod
    def _from_bytes(cls, data: bytes, rest, source: str, examples=None) -> "Skeleton":
        if examples is None and hasattr(rest, "example_controls"):
            examples = rest.example_controls
        rest_controls = _rest_controls(rest)
        try:
            joints, end_effectors, labels = _core.parse_skeleton(data, len(rest_controls))
        except FormatError as exc:
            raise FormatError(f"{source}: {exc}") from None
        except InputError as exc:
            raise InputError(f"{source}: {exc}") from None
        joints = [{"name": n, "control": c, "parent": p} for n, c, p in joints]
        try:
            return cls(joints, end_effectors, rest_controls, labels, examples)
        except InputError as exc:
            raise InputError(f"{source}: {exc}") from None

    def to_dict(self) -> dict:
        """The JSON object of the skeleton file (see the module docstring)."""
        joints = [{"name": j["name"], "control": j["control"], "parent": j["parent"], "type": "ball"} for j in self._joints]
        out = {"format": _FORMAT, "version": 1}
        if self._labels is not None:
            out["labels"] = list(self._labels)
        out.update({"joints": joints, "end_effectors": self.end_effectors})
        return out

    def save(self, path: PathLike) -> Path:
        """Write the skeleton file (atomically); see :func:`save_skeleton`."""
        return save_skeleton(self, path)

    # ------------------------------------------------------------------ properties
    @property
    def n_controls(self) -> int:
        """K, the model's control points, on which the joints sit."""
        return self._s.n_controls

    @property
    def joints(self) -> list[dict]:
        """The joints as in the file: ``name``, ``control``, ``parent``, ``type``."""
        return [dict(j) for j in self._joints]

    @property
    def labels(self) -> Optional[list[str]]:
        """The K control labels of the file, or None."""
        return None if self._labels is None else list(self._labels)

    @property
    def end_effectors(self) -> list[int]:
        """Control indices of the end effectors, in target order."""
        return list(self._s.end_effectors)

    @property
    def internal_controls(self) -> list[int]:
        """Control indices driven by the IK (not end effectors), ascending."""
        return list(self._s.internal_controls)

    @property
    def rest(self) -> np.ndarray:
        """(K, 3) rest control positions."""
        return self._s.rest

    @property
    def has_prior(self) -> bool:
        """Whether the skeleton has a pose prior (it was given the examples' controls)."""
        return bool(self._s.has_prior)

    @property
    def prior_choices(self) -> list[tuple[int, str, float, float]]:
        """Per internal control, the pose prior's leave-one-out choices: (control, features
        ("affine" or "quadratic"), ridge λ, RBF residual width scale or 0 for none)."""
        return [tuple(x) for x in self._s.prior_choices]

    @property
    def scale(self) -> float:
        """The largest side of the rest controls' bounding box: the unit of damping and tolerance."""
        return self._s.scale

    # ------------------------------------------------------------------ solving
    def solve_ik(self, targets, *, start=None, damping: float = 0.02, max_iterations: int = 500,
                 tolerance: float = 1e-6, method: Optional[str] = None) -> IkResult:
        """All K control positions whose end effectors best reach ``targets``.

        Unreachable targets give the nearest reachable pose; never NaN.

        Parameters
        ----------
        targets : (E, 3) or (F, E, 3)
            End-effector positions (``end_effectors`` order); a sequence solves each frame
            starting from the previous frame's solution.
        start : (K, 3), optional
            The pose to start from (default: the rest pose).
        damping, tolerance : float
            Fractions of :attr:`scale`: DLS damping (> 0) and the stopping distance.
        max_iterations : int
            Per frame.
        method : {"prior", "prior_start", "dls"}, optional
            See ``IK_METHODS``; default ``"prior"`` when the skeleton has a pose prior, else
            ``"dls"``. With the prior, targets the rigid skeleton cannot reach to 1e-3 of
            :attr:`scale` are replaced by the positions it reaches; ``max_error`` is the
            distance from the targets.
        """
        if method is None:
            method = "prior" if self.has_prior else "dls"
        if method not in IK_METHODS:
            raise InputError(f"unknown IK method {method!r} (one of {', '.join(IK_METHODS)})")
        if method != "dls" and not self.has_prior:
            raise InputError(f"IK method {method!r} needs the training examples' controls (build the "
                             f"skeleton from a Model, or pass examples=)")
        t = np.asarray(targets, dtype=np.float64)
        e = len(self.end_effectors)
        if t.ndim not in (2, 3) or t.shape[-2:] != (e, 3):
            raise InputError(f"IK targets must have shape ({e}, 3) or (F, {e}, 3), got {t.shape}")
        s = self.rest if start is None else np.asarray(start, dtype=np.float64)
        if s.shape != (self.n_controls, 3):
            raise InputError(f"IK start must have shape ({self.n_controls}, 3), got {s.shape}")
        if isinstance(max_iterations, bool) or not isinstance(max_iterations, (int, np.integer)) or max_iterations < 0:
            raise InputError(f"max_iterations must be a non-negative integer, got {max_iterations!r}")
        args = (float(damping), int(max_iterations), float(tolerance), method)
        s = np.ascontiguousarray(s)
        if t.ndim == 2:
            c, it, err = self._s.solve(s, np.ascontiguousarray(t), *args)
            return IkResult(c, int(it), float(err))
        c, it, err = self._s.solve_sequence(s, np.ascontiguousarray(t), *args)
        return IkResult(c, it, err)

    def __repr__(self) -> str:
        return (f"Skeleton(joints={len(self._joints)}, controls={self.n_controls}, "
                f"end_effectors={self.end_effectors}, prior={self.has_prior})")


def load_skeleton(path: PathLike, rest) -> Skeleton:
    """Read a skeleton file; see :meth:`Skeleton.load`."""
    return Skeleton.load(path, rest)


def save_skeleton(skeleton: Skeleton, path: PathLike) -> Path:
    """Write ``skeleton`` as a skeleton file (JSON, atomically); returns the path."""
    from .report import write_json

    p = Path(path)
    write_json(p, skeleton.to_dict())
    return p


def suggest_skeleton(rest, end_effectors: Sequence[int], *, faces=None, vertices=None, controls=None,
                     metric: str = "geodesic", labels=None, examples=None) -> Skeleton:
    """A skeleton for any model: a tree over its K controls rooted at the first end effector.

    The tree is the minimum spanning tree of the controls' pairwise distances: edge-path
    (geodesic) distances on the mesh with ``metric="geodesic"`` (needs ``vertices``, ``faces``
    and the control vertex indices ``controls``), straight-line ones with ``"euclidean"``.
    Every control gets one ball joint; its parent is the next control towards the root.

    Parameters
    ----------
    rest : (K, 3) array, or a Model
        The controls' rest positions (a Model also gives its mesh, control vertices and
        examples).
    end_effectors : sequence of int
        Control indices, the root first.
    """
    if hasattr(rest, "controls") and hasattr(rest, "faces"):
        model = rest
        vertices = np.asarray(model.rest) if vertices is None else vertices
        faces = np.asarray(model.faces) if faces is None else faces
        controls = np.asarray(model.controls) if controls is None else controls
        if examples is None:
            examples = model.example_controls
    r = _rest_controls(rest)
    k = len(r)
    ee = [_index(e, "end effector") for e in end_effectors]
    if not ee:
        raise InputError("suggest_skeleton needs at least one end effector (the root)")
    if any(e >= k for e in ee):
        raise InputError(f"end effectors {[e for e in ee if e >= k]} are out of range (there are {k} controls)")
    if len(set(ee)) != len(ee):
        raise InputError(f"end effectors {ee} list a control twice")
    if metric == "euclidean":
        dist = np.linalg.norm(r[:, None] - r[None], axis=2)
    elif metric == "geodesic":
        if vertices is None or faces is None or controls is None:
            raise InputError("metric=\"geodesic\" needs the mesh (vertices, faces) and the control vertex indices")
        from .geometry import Geodesic

        ctrl = np.asarray(controls, dtype=np.int64)
        if ctrl.shape != (k,):
            raise InputError(f"{len(ctrl)} control vertex indices for {k} control points")
        geo = Geodesic(np.asarray(vertices, dtype=np.float64), np.asarray(faces))
        dist = np.stack([np.asarray(geo.distance([int(c)]))[ctrl] for c in ctrl])
        dist = 0.5 * (dist + dist.T)
        if not np.isfinite(dist).all():
            raise InputError("some control points are on different mesh components (no edge path joins them); "
                             "use metric=\"euclidean\"")
    else:
        raise InputError(f"unknown skeleton metric {metric!r} (geodesic or euclidean)")
    parent = _spanning_tree(dist, ee[0])
    if labels is not None and len(labels) != k:
        raise InputError(f"suggest_skeleton: {len(labels)} labels for {k} control points")
    names = list(labels) if labels is not None else [f"c{c:02d}" for c in range(k)]
    joints = [{"name": str(names[c]), "control": c, "parent": parent[c], "type": "ball"} for c in range(k)]
    return Skeleton(joints, ee, r, labels=labels if labels is not None else names, examples=examples)


def _spanning_tree(dist: np.ndarray, root: int) -> list:
    """Prim's minimum spanning tree of a dense (K, K) distance matrix: the parent of each node
    (None for ``root``); ties go to the lower index, so the result is deterministic."""
    k = len(dist)
    parent: list = [None] * k
    inside = np.zeros(k, dtype=bool)
    inside[root] = True
    best = dist[root].astype(np.float64).copy()
    via = np.full(k, root)
    for _ in range(k - 1):
        cand = np.where(inside, np.inf, best)
        c = int(np.argmin(cand))
        inside[c] = True
        parent[c] = int(via[c])
        closer = (dist[c] < best) & ~inside
        best[closer] = dist[c][closer]
        via[closer] = c
    return parent


def _rest_controls(rest) -> np.ndarray:
    if hasattr(rest, "rest") and hasattr(rest, "controls"):  # a Model
        rest = np.asarray(rest.rest)[np.asarray(rest.controls)]
    r = np.asarray(rest, dtype=np.float64)
    if r.ndim != 2 or r.shape[1] != 3:
        raise InputError(f"skeleton rest controls must have shape (K, 3), got {r.shape}")
    return np.ascontiguousarray(r)


def _index(value, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise InputError(f"skeleton {what} must be an integer, got {value!r}")
    if value < 0:
        raise InputError(f"skeleton {what} {value} is negative")
    return int(value)
