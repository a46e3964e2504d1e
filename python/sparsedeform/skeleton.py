"""End-effector IK over the control points: a skeleton file and damped least squares (§8).

The skeleton file (``skeleton.json``, as the demo hand writes it) is JSON::

    {"format": "sparsedeform-skeleton", "version": 1,
     "labels": [K control labels],
     "joints": [{"name": "palm_root", "control": 0, "parent": null, "type": "ball"}, ...],
     "end_effectors": [control indices]}

``parent`` is an index into ``joints``; every joint is a ball-and-socket (3-DoF) joint. The
rest positions (and so the bone lengths) are the model's rest control positions. The solver
is the core's (``crates/sparsedeform/src/ik.rs``): Buss & Kim's damped least squares.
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

__all__ = ["Skeleton", "IkResult", "load_skeleton"]

PathLike = Union[str, "os.PathLike[str]"]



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
        Rest control positions (a Model gives ``model.rest[model.controls]``).
    labels : list of K str, optional
    """

    def __init__(self, joints: Sequence[dict], end_effectors: Sequence[int], rest, labels=None) -> None:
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
        self._s = _core.Skeleton(names, controls, parents, ee, rest)
        self._joints = [{"name": n, "control": c, "parent": p} for n, c, p in zip(names, controls, parents)]
        self._labels = None if labels is None else [str(x) for x in labels]

    # ------------------------------------------------------------------ files
    @classmethod
    def from_dict(cls, data: dict, rest, source: str = "skeleton") -> "Skeleton":
        """A skeleton from the JSON object of a skeleton file (see the module docstring)."""
        try:
            text = json.dumps(data)
        except (TypeError, ValueError, RecursionError) as exc:
            raise FormatError(f"{source}: not a skeleton file ({exc})") from None
        return cls._from_bytes(text.encode(), rest, source)

    @classmethod
    def load(cls, path: PathLike, rest) -> "Skeleton":
        """Read a skeleton file; ``rest``: the (K, 3) rest controls or the Model it drives.

        The file is parsed and validated by the core (``skeleton_format.rs``), the same
        definition the viewer uses, so both accept exactly the same files.
        """
        from .formats import read_file_bytes

        p = Path(path)
        return cls._from_bytes(read_file_bytes(p, "skeleton file"), rest, str(p))

    @classmethod
    def _from_bytes(cls, data: bytes, rest, source: str) -> "Skeleton":
        rest = _rest_controls(rest)
        try:
            joints, end_effectors, labels = _core.parse_skeleton(data, len(rest))
        except FormatError as exc:
            raise FormatError(f"{source}: {exc}") from None
        except InputError as exc:
            raise InputError(f"{source}: {exc}") from None
        joints = [{"name": n, "control": c, "parent": p} for n, c, p in joints]
        try:
            return cls(joints, end_effectors, rest, labels)
        except InputError as exc:
            raise InputError(f"{source}: {exc}") from None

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
    def scale(self) -> float:
        """The largest side of the rest controls' bounding box: the unit of damping and tolerance."""
        return self._s.scale

    # ------------------------------------------------------------------ solving
    def solve_ik(self, targets, *, start=None, damping: float = 0.02, max_iterations: int = 500,
                 tolerance: float = 1e-6) -> IkResult:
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
        """
        t = np.asarray(targets, dtype=np.float64)
        e = len(self.end_effectors)
        if t.ndim not in (2, 3) or t.shape[-2:] != (e, 3):
            raise InputError(f"IK targets must have shape ({e}, 3) or (F, {e}, 3), got {t.shape}")
        s = self.rest if start is None else np.asarray(start, dtype=np.float64)
        if s.shape != (self.n_controls, 3):
            raise InputError(f"IK start must have shape ({self.n_controls}, 3), got {s.shape}")
        if isinstance(max_iterations, bool) or not isinstance(max_iterations, (int, np.integer)) or max_iterations < 0:
            raise InputError(f"max_iterations must be a non-negative integer, got {max_iterations!r}")
        args = (float(damping), int(max_iterations), float(tolerance))
        s = np.ascontiguousarray(s)
        if t.ndim == 2:
            c, it, err = self._s.solve(s, np.ascontiguousarray(t), *args)
            return IkResult(c, int(it), float(err))
        c, it, err = self._s.solve_sequence(s, np.ascontiguousarray(t), *args)
        return IkResult(c, it, err)

    def __repr__(self) -> str:
        return (f"Skeleton(joints={len(self._joints)}, controls={self.n_controls}, "
                f"end_effectors={self.end_effectors})")


def load_skeleton(path: PathLike, rest) -> Skeleton:
    """Read a skeleton file; see :meth:`Skeleton.load`."""
    return Skeleton.load(path, rest)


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
