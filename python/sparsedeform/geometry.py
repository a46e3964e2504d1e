"""Geometry and registration: meshes, normals, subdivision, rigid alignment, geodesics.

Thin conveniences over the Rust core (``sparsedeform._core``): they accept anything
array-like, coerce dtypes and shapes, and return numpy arrays.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from . import _core
from .errors import InputError, SparseDeformError

__all__ = [
    "Mesh",
    "RigidTransform",
    "Geodesic",
    "as_points",
    "as_faces",
    "vertex_normals",
    "loop_subdivide",
    "rigid_align",
    "align_frames",
    "rms_error",
    "suggest_controls",
]


def as_points(x, what: str = "vertices") -> np.ndarray:
    """``x`` as a C-contiguous (N, 3) float64 array; raises InputError otherwise."""
    try:
        a = np.ascontiguousarray(x, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise InputError(f"{what} must be numeric: {e}") from None
    if a.ndim != 2 or a.shape[1] != 3:
        raise InputError(f"{what} must have shape (N, 3), got {a.shape}")
    return a


def as_faces(x) -> np.ndarray:
    """``x`` as a C-contiguous (T, 3) int64 array; raises InputError otherwise."""
    a = np.asarray(x)
    if a.dtype.kind not in "iu":
        if a.dtype.kind == "f" and a.size and np.all(np.mod(a, 1) == 0):
            a = a.astype(np.int64)
        else:
            raise InputError(f"faces must be integer vertex indices, got dtype {a.dtype}")
    if a.ndim != 2 or a.shape[1] != 3:
        raise InputError(f"faces must have shape (T, 3), got {a.shape}")
    return np.ascontiguousarray(a, dtype=np.int64)


@dataclass(frozen=True)
class Mesh:
    """A validated triangle mesh.

    vertices : (V, 3) float64
    faces    : (T, 3) int64, counter-clockwise seen from outside
    """

    vertices: np.ndarray
    faces: np.ndarray

    def __post_init__(self) -> None:
        v, f = as_points(self.vertices), as_faces(self.faces)
        _core.validate_mesh(v, f)
        v.flags.writeable = False
        f.flags.writeable = False
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)

    @property
    def n_vertices(self) -> int:
        """V, the vertex count."""
        return len(self.vertices)

    @property
    def n_faces(self) -> int:
        """T, the triangle count."""
        return len(self.faces)

    def edges(self) -> np.ndarray:
        """(E, 2) int64 undirected edges, ``a < b``, sorted."""
        return _core.mesh_edges(self.vertices, self.faces)

    def vertex_normals(self, weighting: str = "angle") -> np.ndarray:
        """(V, 3) unit normals, faces weighted by ``"angle"`` (default) or ``"area"``."""
        return _core.vertex_normals(self.vertices, self.faces, weighting)

    def vertex_neighbours(self) -> list[np.ndarray]:
        """For each vertex, the sorted indices of the vertices sharing an edge with it."""
        e = self.edges()
        both = np.concatenate([e, e[:, ::-1]])
        order = np.lexsort((both[:, 1], both[:, 0]))
        both = both[order]
        splits = np.searchsorted(both[:, 0], np.arange(1, self.n_vertices))
        return np.split(both[:, 1], splits)

    def bounding_box(self) -> tuple[np.ndarray, np.ndarray]:
        """(min (3,), max (3,)) corners."""
        return self.vertices.min(axis=0), self.vertices.max(axis=0)

    def largest_side(self) -> float:
        """The largest side of the bounding box (the unit of the Table 2 error)."""
        lo, hi = self.bounding_box()
        return float(np.max(hi - lo))

    def with_vertices(self, vertices) -> "Mesh":
        """Same topology, new positions (V, 3)."""
        v = as_points(vertices)
        if len(v) != self.n_vertices:
            raise InputError(f"expected {self.n_vertices} vertices, got {len(v)}")
        return Mesh(v, self.faces)


def vertex_normals(vertices, faces, weighting: str = "angle") -> np.ndarray:
    """(V, 3) unit vertex normals of a mesh; see :meth:`Mesh.vertex_normals`."""
    return _core.vertex_normals(as_points(vertices), as_faces(faces), weighting)


def loop_subdivide(vertices, faces, levels: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Loop subdivision, ``levels`` times (0 returns a copy).

    Returns (vertices (V', 3) float64, faces (4^levels T, 3) int64). The first V vertices
    of each level are the old vertices (moved), followed by one vertex per sorted edge.
    """
    if not isinstance(levels, (int, np.integer)) or levels < 0 or levels > 4:
        raise InputError(f"subdivision levels must be an integer in 0..4, got {levels!r}")
    return _core.loop_subdivide(as_points(vertices), as_faces(faces), int(levels))


@dataclass(frozen=True)
class RigidTransform:
    """``target ≈ scale · rotation @ source + translation`` (a ``target_from_source``)."""

    rotation: np.ndarray  # (3, 3), det +1
    translation: np.ndarray  # (3,)
    scale: float = 1.0

    def apply(self, points) -> np.ndarray:
        """Transform (..., 3) points."""
        from .formats import as_real

        p = as_real(points, "points")
        return self.scale * p @ self.rotation.T + self.translation

    def inverse(self) -> "RigidTransform":
        """The ``source_from_target`` transform."""
        r = self.rotation.T
        return RigidTransform(r, -(r @ self.translation) / self.scale, 1.0 / self.scale)


def rigid_align(source, target, indices: Optional[Sequence[int]] = None, *, weights=None,
                with_scale: bool = False) -> RigidTransform:
    """Least-squares rigid transform mapping ``source`` (N, 3) onto ``target`` (N, 3).

    Kabsch over all points, or over the corresponding points ``indices`` only (the paper
    aligns scans from a few picked points); ``with_scale`` adds a uniform scale (Umeyama).
    """
    s, t = as_points(source, "source"), as_points(target, "target")
    idx = None if indices is None else [int(i) for i in _index_list(indices, len(s))]
    w = None if weights is None else np.ascontiguousarray(weights, dtype=np.float64)
    r, tr, sc = _core.rigid_align(s, t, idx, w, bool(with_scale))
    return RigidTransform(r, tr, sc)


def align_frames(frames, reference: int = 0, indices: Optional[Sequence[int]] = None
                 ) -> tuple[np.ndarray, list[RigidTransform]]:
    """Rigidly align every frame (F, V, 3) to frame ``reference``.

    Returns (aligned frames (F, V, 3), per-frame ``reference_from_frame`` transforms).
    """
    from .formats import as_real

    f = as_real(frames, "frames")
    if f.ndim != 3 or f.shape[2] != 3:
        raise InputError(f"frames must have shape (F, V, 3), got {f.shape}")
    if not 0 <= reference < len(f):
        raise InputError(f"reference frame {reference} is out of range (there are {len(f)} frames)")
    bad = ~np.isfinite(f).all(axis=2)
    if bad.any():
        frame, vertex = (int(i) for i in np.argwhere(bad)[0])
        raise InputError(f"frame {frame} vertex {vertex} has a non-finite coordinate {tuple(f[frame, vertex].tolist())}")
    ref = f[reference]
    transforms = []
    for i, x in enumerate(f):
        try:
            transforms.append(rigid_align(x, ref, indices))
        except SparseDeformError as exc:
            raise type(exc)(f"aligning frame {i} to frame {reference}: {exc}") from None
    aligned = np.stack([t.apply(x) for t, x in zip(transforms, f)])
    bad = ~np.isfinite(aligned).all(axis=2)
    if bad.any():
        frame, vertex = (int(i) for i in np.argwhere(bad)[0])
        raise InputError(f"aligning frame {frame} to frame {reference} overflows at vertex {vertex} "
                         f"(coordinates {tuple(f[frame, vertex].tolist())} are too large)")
    return aligned, transforms


def rms_error(predicted, truth, reference) -> float:
    """RMS vertex distance in units of the reference's largest bounding-box side.

    The error measure of the paper's Table 2; ``predicted`` and ``truth`` are (V, 3) in the
    same frame, ``reference`` (V', 3) sets the unit.
    """
    return _core.rms_error(as_points(predicted, "predicted"), as_points(truth, "truth"),
                           as_points(reference, "reference"))


class Geodesic:
    """Geodesic distances on one mesh: shortest paths along the edges (default) or the heat
    method (factorised on its first use, then reused).

    ``time_factor`` is the heat time in units of the squared mean edge length (default 1).
    """

    def __init__(self, vertices, faces, *, time_factor: float = 1.0) -> None:
        self._g = _core.Geodesic(as_points(vertices), as_faces(faces), float(time_factor))

    @property
    def n_vertices(self) -> int:
        """V, the vertex count of the mesh."""
        return self._g.n_vertices

    def distance(self, sources, method: str = "edges") -> np.ndarray:
        """(V,) geodesic distance from the nearest of ``sources`` (vertex indices).

        ``method="edges"`` (default): shortest paths along the mesh edges (Dijkstra), an upper
        bound of the geodesic distance, a few percent above it on even meshes, that never
        breaks down (what the control sets use); ``inf`` where unreachable.
        ``method="heat"``: the heat method on the intrinsic Delaunay triangulation, smooth and
        within 2–3% on well-shaped and on sliver-filled flat meshes; on the shared horse, face
        and samba meshes 0.5–11% of the vertices still come out nearer than their
        straight-line distance from the source (7–98% on the extrinsic triangulation, before
        session 4), so edge paths stay the default.
        """
        idx = [int(i) for i in _index_list(sources, self.n_vertices)]
        if method == "heat":
            return self._g.distance(idx)
        if method == "edges":
            return self._g.edge_distance(idx)
        raise InputError(f"unknown geodesic method {method!r}; choose 'heat' or 'edges'")

    def farthest_points(self, n: int, start: Optional[int] = None) -> np.ndarray:
        """(n,) int64 farthest-point samples, deterministic."""
        return self._g.farthest_points(int(n), None if start is None else int(start))


def suggest_controls(vertices, faces, n: int = 16) -> np.ndarray:
    """Suggest ``n`` control vertices by geodesic farthest-point sampling; (n,) int64."""
    return Geodesic(vertices, faces).farthest_points(n)


def _index_list(indices, n: int) -> np.ndarray:
    a = np.asarray(indices)
    if a.ndim != 1 or (a.size and a.dtype.kind not in "iu"):
        raise InputError(f"indices must be a 1-D list of integers, got {a.dtype} {a.shape}")
    bad = np.flatnonzero((a < 0) | (a >= n))
    if bad.size:
        raise InputError(f"index {int(a[bad[0]])} is out of range (there are {n})")
    return a.astype(np.int64)
