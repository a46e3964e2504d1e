"""Registering raw scans (paper §5): markers, retiling, rigid alignment and template fitting.

Turns independently scanned meshes of different topology into the registered, same-topology
example set the model trains on, and keeps the scans as detail meshes for the fine-scale
layer. Per scan: rigid (Kabsch) alignment to the template from picked corresponding points,
then non-rigid fitting of the template onto the scan (the Rust core's
``template_fitting``: as-rigid-as-possible non-rigid ICP with a falling stiffness, closest
points on a BVH, boundary/normal/distance rejection).

Marker files: one CSV per scan, named after the scan's file stem (``pose3.ply`` →
``pose3.csv``), one line ``template_vertex,x,y,z`` per marker: a template vertex index and
its point on the scan, in the scan's coordinates. Blank lines, ``#`` comments and a header
line ``template_vertex,x,y,z`` are allowed.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Optional, Sequence, Union

import numpy as np

from . import _core
from .errors import FormatError, InputError, SparseDeformError
from .formats import ExampleSet, atomic_write, load_mesh
from .geometry import Mesh, RigidTransform, as_faces, as_points

__all__ = [
    "Registration",
    "register",
    "retile",
    "load_markers",
    "save_markers",
    "mesh_defects",
    "check_mesh",
    "suggest_markers",
    "FIT_DEFAULTS",
    "parse_fit_option",
]

#: The core's default fitting options (``stiffness`` schedule, ``marker_weight``, ...).
FIT_DEFAULTS: dict = dict(_core.fit_defaults())

MARKER_HEADER = "template_vertex,x,y,z"


def parse_fit_option(text: str) -> tuple[str, Any]:
    """``KEY=VALUE`` for one fitting option of :func:`register` (the command lines'
    ``--option``), the value parsed as its default's type: a comma-separated list
    (``stiffness``, ``graph_data``; may be empty), an integer, ``true``/``false`` (or 1/0,
    yes/no) for a flag, or a finite number. The ranges are the core's to check.
    :class:`InputError` naming the problem otherwise."""
    key, eq, value = (x.strip() for x in str(text).partition("="))
    if not eq:
        raise InputError(f"{text!r}: expected KEY=VALUE")
    if key not in FIT_DEFAULTS:
        raise InputError(f"{key!r} is not a fitting option (known: {', '.join(FIT_DEFAULTS)})")
    default = FIT_DEFAULTS[key]
    try:
        if isinstance(default, bool):
            flags = {"true": True, "1": True, "yes": True, "false": False, "0": False, "no": False}
            if value.lower() not in flags:
                raise ValueError
            return key, flags[value.lower()]
        if isinstance(default, list):
            parsed = [float(x) for x in value.split(",") if x.strip()]
        elif isinstance(default, int):
            return key, int(value)
        else:
            parsed = [float(value)]
    except ValueError:
        kind = "true or false" if isinstance(default, bool) else "an integer" if isinstance(default, int) \
            else "comma-separated numbers" if isinstance(default, list) else "a number"
        raise InputError(f"{text!r}: {key} takes {kind}") from None
    if not all(math.isfinite(x) for x in parsed):
        raise InputError(f"{text!r}: {key} must be finite")
    return key, (parsed if isinstance(default, list) else parsed[0])

MeshLike = Union[str, os.PathLike, Mesh, tuple]


# --------------------------------------------------------------------------------------------
# Marker files


def load_markers(path, n_vertices: Optional[int] = None) -> tuple[np.ndarray, np.ndarray]:
    """Read a marker CSV: returns (template vertices (K,) int64, points on the scan (K, 3)).

    Raises FormatError for a missing file or a malformed line (naming the line), InputError
    for an index outside ``0..n_vertices-1``, a template vertex listed twice, or fewer than 3
    markers.
    """
    source = Path(path)
    try:
        text = source.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FormatError(f"{source}: marker file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise FormatError(f"{source}: cannot read the marker file ({e})") from None
    vertices: list[int] = []
    points: list[list[float]] = []
    seen: dict[int, int] = {}
    for line_no, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        if line.replace(" ", "").lower() == MARKER_HEADER and not vertices:
            continue
        fields = [f.strip() for f in line.split(",")]
        if len(fields) != 4:
            raise FormatError(f"{source}:{line_no}: expected 4 fields '{MARKER_HEADER}', got {len(fields)}: {raw.strip()!r}")
        try:
            v = int(fields[0])
        except ValueError:
            raise FormatError(f"{source}:{line_no}: template vertex {fields[0]!r} is not an integer") from None
        try:
            xyz = [float(f) for f in fields[1:]]
        except ValueError:
            raise FormatError(f"{source}:{line_no}: coordinates {fields[1:]} are not numbers") from None
        if not all(math.isfinite(c) for c in xyz):
            raise InputError(f"{source}:{line_no}: non-finite marker coordinate {xyz}")
        if v < 0 or (n_vertices is not None and v >= n_vertices):
            bound = "" if n_vertices is None else f" (the template has {n_vertices} vertices)"
            raise InputError(f"{source}:{line_no}: template vertex {v} is out of range{bound}")
        if v in seen:
            raise InputError(f"{source}:{line_no}: template vertex {v} already has a marker on line {seen[v]}")
        seen[v] = line_no
        vertices.append(v)
        points.append(xyz)
    if len(vertices) < 3:
        raise InputError(f"{source}: registration needs at least 3 markers, the file has {len(vertices)}")
    return np.asarray(vertices, dtype=np.int64), np.asarray(points, dtype=np.float64)


def save_markers(path, vertices, points) -> None:
    """Write a marker CSV (atomically): ``vertices`` (K,) template indices, ``points`` (K, 3)."""
    v = np.asarray(vertices)
    pts = as_points(points, "marker points")
    if v.ndim != 1 or v.dtype.kind not in "iu" or len(v) != len(pts):
        raise InputError(f"markers: expected (K,) integer vertices and (K, 3) points, got {v.shape} and {pts.shape}")
    with atomic_write(Path(path)) as temp:
        with open(temp, "w", encoding="utf-8") as f:
            f.write(MARKER_HEADER + "\n")
            for i, q in zip(v, pts):
                f.write(f"{int(i)},{q[0]:.17g},{q[1]:.17g},{q[2]:.17g}\n")


def suggest_markers(template: "MeshLike", n: int) -> tuple[np.ndarray, np.ndarray]:
    """Where to place ``n`` markers on ``template`` (a path, a :class:`Mesh` or (vertices,
    faces)): geodesic farthest points along the edges, extremities first (every limb's tip
    before any second marker on the torso), deterministic. Returns (template vertices (n,)
    int64, their coordinates (n, 3)). Raises InputError for ``n`` outside 3..#V."""
    from .geometry import Geodesic

    v, f, _ = _as_mesh(template, "template")
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 3 <= n <= len(v):
        raise InputError(f"suggest markers: expected 3 to {len(v)} markers (the template's vertex count), got {n!r}")
    idx = Geodesic(v, f).farthest_points(int(n))
    return idx.astype(np.int64), np.asarray(v, dtype=np.float64)[idx]


# --------------------------------------------------------------------------------------------
# Mesh checks and retiling


def mesh_defects(vertices, faces) -> dict:
    """Defects that registration cares about.

    Returns ``{"non_manifold_edges": (N, 2) int64, "degenerate_faces": (D,) int64,
    "boundary_edges": int}``: edges of three or more triangles, zero-area triangles, and the
    number of border edges (holes or open borders).
    """
    return dict(_core.mesh_defects(as_points(vertices), as_faces(faces)))


def check_mesh(vertices, faces, what: str, *, allow_degenerate: bool = False) -> dict:
    """Raise InputError naming ``what`` if the mesh is non-manifold (or has zero-area triangles,
    unless ``allow_degenerate``); returns :func:`mesh_defects` otherwise."""
    d = mesh_defects(vertices, faces)
    nm = d["non_manifold_edges"]
    if len(nm):
        raise InputError(f"{what} is not edge-manifold: {len(nm)} edge(s) are shared by three or more "
                         f"triangles, the first between vertices {int(nm[0, 0])} and {int(nm[0, 1])}")
    deg = d["degenerate_faces"]
    if len(deg) and not allow_degenerate:
        raise InputError(f"{what} has {len(deg)} zero-area triangle(s), the first is triangle {int(deg[0])}")
    return d


def retile(vertices, faces, target_vertices: int, *, smoothing_steps: int = 1,
           smoothing_strength: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """A smooth low-res template from a (high-res) reference scan (§5 "retiling").

    Quadric edge-collapse simplification (``fast-simplification``) to about
    ``target_vertices`` vertices, then ``smoothing_steps`` implicit cotangent-Laplacian steps
    of ``smoothing_strength`` (squared mean edge lengths; the Rust core). Smoothing is a
    mean-curvature flow and shrinks thin parts (a cylinder of radius r by about
    ``strength·steps·h²/r`` for edge length h), hence the mild default. Returns
    (vertices (V', 3) float64, faces (T', 3) int64); unreferenced vertices are dropped.
    Raises InputError when the result is not a usable (manifold, non-degenerate) mesh.
    """
    import fast_simplification

    v, f = as_points(vertices), as_faces(faces)
    _core.validate_mesh(v, f)
    if not isinstance(target_vertices, (int, np.integer)) or target_vertices < 4:
        raise InputError(f"retiling needs a target of at least 4 vertices, got {target_vertices!r}")
    if target_vertices < len(v):
        reduction = 1.0 - target_vertices / len(v)
        sv, sf = fast_simplification.simplify(v, f.astype(np.int32), target_reduction=reduction)
        v, f = _compact(np.asarray(sv, dtype=np.float64), np.asarray(sf, dtype=np.int64))
    check_mesh(v, f, "the retiled template", allow_degenerate=True)
    f = _drop_degenerate(v, f)
    v, f = _compact(v, f)
    if smoothing_steps:
        v = _core.laplacian_smoothing(v, f, float(smoothing_strength), int(smoothing_steps))
    check_mesh(v, f, "the retiled template")
    return v, f


def _compact(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    used = np.unique(f)
    remap = np.full(len(v), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return np.ascontiguousarray(v[used]), np.ascontiguousarray(remap[f])


def _drop_degenerate(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    deg = mesh_defects(v, f)["degenerate_faces"]
    if len(deg):
        f = np.delete(f, deg, axis=0)
    return f


# --------------------------------------------------------------------------------------------
# Registration


@dataclass
class Registration:
    """The output of :func:`register`.

    examples   : the registered same-topology example set (template topology), every frame in
                 the template's coordinate frame; ``names`` are the scans' names
    errors     : per example a dict: ``name``, ``rms_distance`` (RMS distance of the fitted
                 vertices to the scan over accepted matches, in units of the template's
                 largest bounding-box side), ``marker_rms`` (same unit), ``matched`` (fraction
                 of vertices with an accepted closest point), ``iterations``,
                 ``rejected_markers`` (template vertices of markers dropped as wrong),
                 ``graph_used`` (whether the fit started from the deformation graph's stage
                 rather than the linear marker stage), ``limbs_turned`` (off-scan regions the
                 limb search turned, see ``limb_search``), ``limbs_tried`` (regions turned
                 and refitted, the refit kept or not: more than ``limbs_turned`` when a second
                 fit ran and was dropped), ``seconds``, ``scan_defects``
    details    : the scans as detail meshes for the fine-scale layer: (vertices (V_s, 3),
                 faces (T_s, 3)) each, moved into the template's frame
    transforms : per example ``template_from_scan`` (apply ``.inverse()`` to go back)
    template   : the template the examples share (the retiled one when retiling)
    """

    examples: ExampleSet
    errors: list[dict]
    details: list[tuple[np.ndarray, np.ndarray]]
    transforms: list[RigidTransform]
    template: Mesh
    options: dict = field(default_factory=dict)

    def report(self) -> dict:
        """A JSON-ready summary: options, per-example errors, their mean and max."""
        rms = [e["rms_distance"] for e in self.errors]
        return {
            "examples": len(self.errors),
            "template_vertices": int(self.template.n_vertices),
            "template_faces": int(self.template.n_faces),
            "fit": self.errors,
            "mean_rms_distance": float(np.mean(rms)),
            "max_rms_distance": float(np.max(rms)),
            "options": self.options,
        }


def _as_mesh(x: MeshLike, what: str) -> tuple[np.ndarray, np.ndarray, str]:
    """(vertices, faces, name) of a path, a Mesh or a (vertices, faces) pair."""
    if isinstance(x, (str, os.PathLike)):
        v, f = load_mesh(x)
        return v, f, Path(x).stem
    if isinstance(x, Mesh):
        return np.asarray(x.vertices), np.asarray(x.faces), what
    if isinstance(x, (tuple, list)) and len(x) == 2:
        v, f = as_points(x[0], f"{what} vertices"), as_faces(x[1])
        try:
            _core.validate_mesh(v, f)
        except SparseDeformError as e:
            raise type(e)(f"{what}: {e}") from None
        return v, f, what
    raise InputError(f"{what}: expected a mesh file path, a Mesh or a (vertices, faces) pair, got {type(x).__name__}")


def _resolve_markers(markers, scans: Sequence[Any], names: list[str], n_vertices: int) -> list[tuple[np.ndarray, np.ndarray]]:
    if isinstance(markers, (str, os.PathLike)):
        folder = Path(markers)
        if not folder.is_dir():
            raise FormatError(f"{folder}: marker folder not found")
        out = []
        for name in names:
            path = folder / f"{name}.csv"
            if not path.exists():
                raise FormatError(f"{path}: no marker file for scan {name!r} (expected {name}.csv in {folder})")
            out.append(load_markers(path, n_vertices))
        return out
    markers = list(markers)
    if len(markers) != len(scans):
        raise InputError(f"{len(scans)} scans but {len(markers)} marker sets")
    out = []
    for name, m in zip(names, markers):
        if isinstance(m, (str, os.PathLike)):
            out.append(load_markers(m, n_vertices))
            continue
        try:
            idx, pts = m
        except (TypeError, ValueError):
            raise InputError(f"markers of {name}: expected (vertices (K,), points (K, 3)) or a CSV path") from None
        idx = np.asarray(idx)
        pts = as_points(pts, f"marker points of {name}")
        if idx.ndim != 1 or (idx.size and idx.dtype.kind not in "iu") or len(idx) != len(pts):
            raise InputError(f"markers of {name}: expected (K,) integer vertices matching (K, 3) points, "
                             f"got {idx.shape} and {pts.shape}")
        if not np.isfinite(pts).all():
            raise InputError(f"markers of {name}: non-finite marker point {int(np.flatnonzero(~np.isfinite(pts).all(1))[0])}")
        bad = np.flatnonzero((idx < 0) | (idx >= n_vertices))
        if bad.size:
            raise InputError(f"markers of {name}: template vertex {int(idx[bad[0]])} is out of range "
                             f"(the template has {n_vertices} vertices)")
        if len(np.unique(idx)) != len(idx):
            raise InputError(f"markers of {name}: a template vertex has two markers")
        if len(idx) < 3:
            raise InputError(f"markers of {name}: registration needs at least 3 markers, got {len(idx)}")
        out.append((idx.astype(np.int64), pts))
    return out


def register(template: MeshLike, scans: Sequence[MeshLike], markers, *, names: Optional[Sequence[str]] = None,
             retile_vertices: Optional[int] = None, smoothing_steps: int = 1, include_template: bool = True,
             with_scale: bool = False, progress: Optional[Callable[[int, int], None]] = None,
             **fit_options) -> Registration:
    """Register raw scans to a template (§5).

    Parameters
    ----------
    template
        The reference mesh: a file path, a :class:`Mesh` or (vertices, faces). Markers index
        its vertices.
    scans
        The other poses, each a path, a Mesh or (vertices, faces), of any topology.
    markers
        A folder of ``<scan stem>.csv`` marker files (see the module docstring), or one entry
        per scan: a CSV path or (template vertices (K,), points on the scan (K, 3)).
    names
        A name per scan (default: the file stems, or ``scan0``, ``scan1``, ...).
    retile_vertices
        Build a smooth low-res template of about this many vertices from ``template``
        (:func:`retile`); marker vertices are moved to the nearest retiled vertex. Default:
        use the template as it is.
    include_template
        Make the template pose the first example (with retiling: the retiled template fitted
        to the reference mesh, which becomes its detail mesh).
    with_scale
        Estimate a uniform scale in the rigid alignment (off by default).
    progress
        Called as ``progress(done, total)`` after each scan.
    fit_options
        Overrides of :data:`FIT_DEFAULTS` (``stiffness``, ``marker_weight``,
        ``marker_rings``, ``marker_iterations``, ``graph_nodes`` (nodes of the embedded
        deformation graph of the large-rotation stage, default 200; per scan the fit starts
        from the graph when its marker-only start lies closer to the scan than the linear
        thin-plate start, see docs/registration-results.md; 0: always the linear start),
        ``graph_data`` (the graph's coarse-ICP data weights per level, default [0.3, 1, 3];
        empty: markers only), ``iterations``, ``tolerance``, ``max_normal_angle`` in degrees,
        ``distance_rejection``, ``reject_boundary``, ``point_to_plane`` (default 1: the
        closest points pull along the scan's normal only, the stiffness sets the tangential
        layout), ``start_shape`` (default True: near the markers the stiffness keeps the marker
        stage's local shape, the stretch the markers measured, and the template's far from
        them; False: the template's everywhere), ``intrinsic_weights`` (default True: the
        stiffness's edges and cotangent weights come from the template's intrinsic Delaunay
        triangulation, all non-negative, so that strips of sliver triangles do not distort
        it; False: the mesh's own edges and weights), ``marker_outlier``, ``limb_search`` (default
        120: a region of the fit left off the scan, a limb without a marker turned the wrong
        way, has its rotations about its joint searched up to this many degrees against the
        part of the scan nothing explains, and the best one, when it halves the region's
        distance, becomes four extra markers for a second fit, kept when it lies closer to
        the scan; 0: off), ``marker_stretch``: a marker farther from more than half of its 6
        geodesically nearest markers than this many times their geodesic distance on the
        template plus 5% of its size is dropped before the fit, default 2, 0 keeps every
        marker; bending does not change geodesic distances, so correct markers on a bent limb
        pass;
        ``wrong_marker_factor``: the older leave-one-out 3D thin-plate test, default 0 (off)).
    """
    unknown = sorted(set(fit_options) - set(FIT_DEFAULTS))
    if unknown:
        raise InputError(f"unknown fitting option(s): {', '.join(unknown)} (known: {', '.join(FIT_DEFAULTS)})")
    opts = {**FIT_DEFAULTS, **fit_options}
    lists = ("stiffness", "graph_data")
    for k in lists:
        opts[k] = [float(s) for s in opts[k]]
    # The core's option types: the counts as int, flags as bool, the rest as float.
    counts, flags = ("marker_rings", "marker_iterations", "graph_nodes", "iterations"), ("reject_boundary", "start_shape", "intrinsic_weights")
    core_options = {k: (v if k in lists else int(v) if k in counts else bool(v) if k in flags else float(v))
                    for k, v in opts.items()}
    core_options["with_scale"] = bool(with_scale)

    tv, tf, tname = _as_mesh(template, "template")
    if isinstance(template, (str, os.PathLike)):
        tname = Path(template).stem
    check_mesh(tv, tf, f"the template ({tname})", allow_degenerate=retile_vertices is not None)
    scans = list(scans)
    if not scans and not include_template:
        raise InputError("nothing to register: no scans and include_template=False")
    loaded = [_as_mesh(s, f"scan{i}") for i, s in enumerate(scans)]
    if names is None:
        names = [n for _, _, n in loaded]
    else:
        names = [str(n) for n in names]
        if len(names) != len(scans):
            raise InputError(f"{len(scans)} scans but {len(names)} names")
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise InputError(f"two scans are named {dup!r}: give distinct names")
    marker_sets = _resolve_markers(markers, scans, names, len(tv))
    # Scans may be non-manifold or have zero-area triangles (raw scans often do): matches
    # there are rejected, and the counts are reported with the fitting errors.
    defects = {name: mesh_defects(sv, sf) for (sv, sf, _), name in zip(loaded, names)}

    # The template the examples share, and the jobs: (name, scan vertices, faces, markers).
    jobs: list[tuple[str, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
    if retile_vertices is not None:
        mv, mf = retile(tv, tf, retile_vertices, smoothing_steps=smoothing_steps)
        from scipy.spatial import cKDTree

        tree = cKDTree(mv)
        remap = tree.query(tv)[1].astype(np.int64)
        new_sets = []
        for idx, pts in marker_sets:
            new_idx = remap[idx]
            _, first = np.unique(new_idx, return_index=True)
            keep = np.sort(first)
            new_sets.append((new_idx[keep], pts[keep]))
        marker_sets = new_sets
        if include_template:
            ref_idx = np.unique(np.concatenate([m[0] for m in marker_sets])) if marker_sets else \
                np.linspace(0, len(mv) - 1, 32).astype(np.int64)
            # On the reference itself each retiled vertex's own nearest reference vertex is its marker.
            ref_pts = tv[cKDTree(tv).query(mv[ref_idx])[1]]
            jobs.append((tname, tv, tf, ref_idx, ref_pts))
    else:
        mv, mf = tv, tf
    template_mesh = Mesh(mv, mf)
    jobs += [(n, sv, sf, idx, pts) for (sv, sf, _), n, (idx, pts) in zip(loaded, names, marker_sets)]

    frames, errors, details, transforms, frame_names = [], [], [], [], []
    total = len(jobs) + (1 if include_template and retile_vertices is None else 0)
    done = 0
    if include_template and retile_vertices is None:
        frames.append(np.array(mv, dtype=np.float64))
        errors.append({"name": tname, "rms_distance": 0.0, "marker_rms": 0.0, "matched": 1.0, "iterations": 0,
                       "rejected_markers": [], "graph_used": False, "limbs_turned": 0, "limbs_tried": 0,
                       "seconds": 0.0})
        details.append((np.array(tv), np.array(tf)))
        transforms.append(RigidTransform(np.eye(3), np.zeros(3), 1.0))
        frame_names.append(tname)
        done += 1
        if progress is not None:
            progress(done, total)
    for name, sv, sf, idx, pts in jobs:
        t0 = time.perf_counter()
        try:
            r = _core.register_scan(template_mesh.vertices, template_mesh.faces, sv, sf, [int(i) for i in idx], pts,
                                    core_options)
        except SparseDeformError as e:
            raise type(e)(f"scan {name}: {e}") from None
        frames.append(r["vertices"])
        errors.append({"name": name, "rms_distance": float(r["rms_distance"]), "marker_rms": float(r["marker_rms"]),
                       "matched": float(np.mean(r["matched"])), "iterations": int(r["iterations"]),
                       "rejected_markers": [int(i) for i in r["rejected_markers"]],
                       "graph_used": bool(r["graph_used"]), "limbs_turned": int(r["limbs_turned"]),
                       "limbs_tried": int(r["limbs_tried"]), "seconds": time.perf_counter() - t0})
        d = defects.get(name) or mesh_defects(sv, sf)
        errors[-1]["scan_defects"] = {"non_manifold_edges": int(len(d["non_manifold_edges"])),
                                      "degenerate_faces": int(len(d["degenerate_faces"])),
                                      "boundary_edges": int(d["boundary_edges"])}
        details.append((r["aligned_scan"], np.array(sf)))
        transforms.append(RigidTransform(r["rotation"], r["translation"], float(r["scale"])))
        frame_names.append(name)
        done += 1
        if progress is not None:
            progress(done, total)
    examples = ExampleSet(np.stack(frames), template_mesh.faces, names=frame_names, source="registration")
    options = {**opts, "with_scale": bool(with_scale), "retile_vertices": retile_vertices,
               "include_template": bool(include_template)}
    return Registration(examples, errors, details, transforms, template_mesh, options)
