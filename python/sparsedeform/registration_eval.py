"""Acceptance measurement of scan registration on simulated scans (issue 7).

``python -m sparsedeform.registration_eval --data ../shared/data --json registration.json``

For each example set (default ``horse-poses`` and ``face-poses``): every pose but frame 0 is
re-meshed independently (quadric simplification to ``--keep`` of its vertices, then seeded
Gaussian jitter of ``--jitter`` mean scan edge lengths per coordinate), ``--markers``
template vertices are spread evenly over frame 0 (nearest vertices to k-means centres) and placed at
their true positions in the pose, frame 0 is registered to every re-meshed pose, and the
Table 2 RMS between each registered mesh (moved back into the scan's frame) and the true pose
is reported in units of frame 0's largest bounding-box side, next to its floor: the RMS
distance of the true pose's vertices to its simulated scan (what the re-meshing and jitter
alone put between a mesh on the scan and the truth). ``--exact`` registers to the true pose
meshes themselves instead (no re-meshing, no jitter): what remains is the fitting's own
tangential error, set by the markers and the deformation prior. Then:

- the leave-one-out error (default method) of a model trained on the registered examples
  against one trained on the originals, and the registered model's predictions measured
  against the true poses;
- robustness: one pose registered again with a wrong marker (moved to the opposite side of
  the bounding box) and with a hole cut in the scan (radius ``--radius``/2 of the bbox side
  around the vertex nearest the centroid); the error is reported near the defect
  (edge-path distance on frame 0 below ``--radius`` of the bbox side: the heat method's far
  field breaks down on these meshes) and far from it, next to
  the clean registration's error on the same vertices.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from .errors import InputError
from .formats import ExampleSet, load_examples
from .geometry import Geodesic, rigid_align, rms_error

__all__ = ["simulate_scan", "spread_vertices", "marker_layout", "local_roughness", "evaluate_set", "main"]

#: The marker layouts ``evaluate_set`` and ``--marker-layout`` know.
LAYOUTS = ("kmeans", "random", "farthest")


def simulate_scan(vertices, faces, *, keep: float, jitter: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A re-meshed, jittered copy of one pose: (vertices (V', 3), faces (T', 3)).

    Quadric simplification to ``keep`` of the vertices (``fast-simplification``), then
    Gaussian noise of ``jitter`` mean edge lengths (of the re-meshed scan) per coordinate,
    from ``numpy.random.default_rng(seed)``.
    """
    import fast_simplification

    from .registration import _compact, _drop_degenerate

    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    sv, sf = fast_simplification.simplify(v, f.astype(np.int32), target_reduction=1.0 - keep)
    sv, sf = _compact(np.asarray(sv, dtype=np.float64), np.asarray(sf, dtype=np.int64))
    sf = _drop_degenerate(sv, sf)
    sv, sf = _compact(sv, sf)
    e = np.concatenate([sf[:, [0, 1]], sf[:, [1, 2]], sf[:, [2, 0]]])
    h = float(np.mean(np.linalg.norm(sv[e[:, 0]] - sv[e[:, 1]], axis=1)))
    rng = np.random.default_rng(seed)
    return sv + rng.normal(scale=jitter * h, size=sv.shape), sf


def spread_vertices(vertices, n: int, seed: int = 0) -> np.ndarray:
    """``n`` distinct vertex indices spread evenly over the surface, as a person placing
    markers would (interior and rim alike): the vertices nearest to the ``n`` k-means centres
    of the vertex positions (k-means++ start from ``seed``; deterministic). (n,) int64."""
    from scipy.cluster.vq import kmeans2
    from scipy.spatial import cKDTree

    v = np.asarray(vertices, dtype=np.float64)
    centres, _ = kmeans2(v, n, minit="++", seed=seed, iter=20)
    tree = cKDTree(v)
    idx: list[int] = []
    for c in centres:
        for k in tree.query(c, k=8)[1]:
            if int(k) not in idx:
                idx.append(int(k))
                break
    return np.asarray(idx, dtype=np.int64)


def marker_layout(vertices, faces, n: int, layout: str = "kmeans", seed: int = 0) -> np.ndarray:
    """``n`` distinct template vertices to carry markers, (n,) int64, deterministic for a seed:
    ``kmeans`` the vertices nearest to k-means centres (:func:`spread_vertices`, every region
    covered), ``random`` uniformly drawn vertices (``numpy.random.default_rng(seed)``: markers
    placed anywhere, limbs may get none), ``farthest`` geodesic farthest points
    (:func:`sparsedeform.registration.suggest_markers`, extremities first; ``seed`` unused)."""
    v = np.asarray(vertices, dtype=np.float64)
    if not isinstance(n, (int, np.integer)) or not 3 <= n <= len(v):
        raise InputError(f"the marker layout needs 3 to {len(v)} markers, got {n!r}")
    if layout == "kmeans":
        return spread_vertices(v, int(n), seed)
    if layout == "random":
        return np.sort(np.random.default_rng(seed).choice(len(v), size=int(n), replace=False)).astype(np.int64)
    if layout == "farthest":
        from .registration import suggest_markers

        return suggest_markers((v, faces), int(n))[0]
    raise InputError(f"unknown marker layout {layout!r} (known: {', '.join(LAYOUTS)})")


def local_roughness(rest, pose, faces) -> float:
    """How far the map from ``rest`` to ``pose`` (same topology) is from locally affine: the
    RMS over vertices of the distance between a vertex's pose position and where the
    least-squares affine map of its 2-ring neighbours (itself left out) from rest to pose puts
    it, in units of the rest mesh's largest bounding-box side (vertices with fewer than 3
    such neighbours are left out). 0 for any affine (rigid, stretched) map and second order in
    the mesh size for a smooth one: it measures the pose's motion at the scale of a vertex's
    neighbourhood, per-vertex jitter and sharp bending alike, which a fit that is smooth at
    that scale cannot follow."""
    import scipy.sparse as sp

    v0 = np.asarray(rest, dtype=np.float64)
    v1 = np.asarray(pose, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    n = len(v0)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    a = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    a = a + a.T
    ring2 = (a @ a + a).tocsr()
    ring2.setdiag(0)
    ring2.eliminate_zeros()
    counts = np.diff(ring2.indptr)
    # Offsets in mean edge lengths, so that the tangential columns weigh like the constant one
    # and a flat neighbourhood's undetermined normal column is cut by the pseudo-inverse.
    h = float(np.mean(np.linalg.norm(v0[e[:, 0]] - v0[e[:, 1]], axis=1)))
    miss = np.full(n, np.nan)
    # Blocks of vertices padded to the block's largest 2-ring (weight 0 on the padding): one
    # batched 4 × 4 solve per vertex, memory bounded by the block, not by the worst pole.
    for lo in range(0, n, 4096):
        rows = np.arange(lo, min(n, lo + 4096))
        rows = rows[counts[rows] >= 3]  # fewer neighbours fix no affine map: left out
        if len(rows) == 0:
            continue
        k = int(counts[rows].max())
        valid = np.arange(k)[None, :] < counts[rows][:, None]
        nbr = np.zeros((len(rows), k), dtype=np.int64)
        nbr[valid] = np.concatenate([ring2.indices[ring2.indptr[i]:ring2.indptr[i + 1]] for i in rows])
        w = valid.astype(np.float64)[..., None]
        x = np.concatenate([(v0[nbr] - v0[rows, None, :]) / h, np.ones((len(rows), k, 1))], axis=2) * w
        y = v1[nbr] * w
        m = np.linalg.pinv(np.einsum("nki,nkj->nij", x, x), rcond=1e-8) @ np.einsum("nki,nkj->nij", x, y)
        # The vertex itself sits at offset 0: its predicted position is the constant row.
        miss[rows] = np.linalg.norm(m[:, 3, :] - v1[rows], axis=1)
    miss = miss[np.isfinite(miss)]
    if len(miss) == 0:
        raise InputError("local roughness needs vertices with at least 3 neighbours within two rings")
    side = float(np.max(v0.max(0) - v0.min(0)))
    return float(np.sqrt(np.mean(miss**2))) / side


def _cut_hole(v: np.ndarray, f: np.ndarray, centre: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    from .registration import _compact

    c = v[f].mean(axis=1)
    keep = np.linalg.norm(c - centre, axis=1) > radius
    return _compact(v, f[keep])


def evaluate_set(ex: ExampleSet, *, n_markers: int = 60, keep: float = 0.6, jitter: float = 0.1, seed: int = 0,
                 radius: float = 0.1, frames: Optional[Sequence[int]] = None, crossval: bool = True,
                 robustness: bool = True, exact: bool = False, fit_options: Optional[dict] = None,
                 layout: str = "kmeans", log=print) -> dict:
    """The measurements above on one example set; returns a JSON-ready dict (``exact``: the
    true pose meshes are the scans; ``fit_options``: passed to every registration, e.g.
    ``{"stiffness": [...]}``; ``layout``: the markers' :func:`marker_layout`, from ``seed``).
    Per pose ``share`` is its RMS over its motion; ``rejected_markers`` are the markers the
    registration dropped (all of them correct here: the simulated markers are exact)."""
    from . import _core
    from .evaluation import crossval as run_crossval
    from .registration import register

    v0, faces = ex.vertices[0], ex.faces
    side = float(np.max(v0.max(0) - v0.min(0)))
    idx = marker_layout(v0, faces, n_markers, layout, seed)
    poses = list(range(1, ex.n_frames)) if frames is None else [int(f) for f in frames]
    bad = [f for f in poses if not 1 <= f < ex.n_frames]
    if bad or not poses:
        raise InputError(f"frames {bad or poses}: the poses are frames 1 to {ex.n_frames - 1}")
    scans, marker_sets = [], []
    for f in poses:
        if exact:
            scans.append((np.array(ex.vertices[f], dtype=np.float64), np.array(faces, dtype=np.int64)))
        else:
            scans.append(simulate_scan(ex.vertices[f], faces, keep=keep, jitter=jitter, seed=seed + f))
        marker_sets.append((idx, ex.vertices[f][idx]))
    t0 = time.perf_counter()
    fit_options = dict(fit_options or {})
    reg = register((v0, faces), scans, marker_sets, names=[ex.names[f] for f in poses], **fit_options)
    seconds = time.perf_counter() - t0
    per_pose = []
    back = [v0.copy()]
    for k, f in enumerate(poses):
        p = reg.transforms[k + 1].inverse().apply(reg.examples.vertices[k + 1])
        back.append(p)
        err = rms_error(p, ex.vertices[f], v0)
        truth = np.asarray(ex.vertices[f], dtype=np.float64)
        floor = float(np.sqrt(np.mean(_core.surface_distances(scans[k][0], np.asarray(scans[k][1], dtype=np.int64), truth) ** 2))) / side
        # How far the template must deform: frame 0 rigidly aligned to the pose, against it.
        motion = rms_error(rigid_align(v0, truth).apply(v0), truth, v0)
        rough = local_roughness(v0, truth, faces)
        dropped = reg.errors[k + 1]["rejected_markers"]
        # A refit tried and not kept (it cost a second fit).
        refit_dropped = reg.errors[k + 1].get("limbs_tried", 0) > reg.errors[k + 1].get("limbs_turned", 0)
        per_pose.append({"frame": f, "rms": err, "floor": floor, "motion": motion, "share": err / motion,
                         "roughness": rough, "scan_vertices": int(len(scans[k][0])), "rejected_markers": dropped,
                         "refit_dropped": refit_dropped, "fit": reg.errors[k + 1]})
        log(f"  frame {f}: RMS {err:.5f} ({100 * err / motion:.1f}% of the motion), floor {floor:.5f}, "
            f"motion {motion:.4f}, roughness {rough:.5f} ({len(scans[k][0])} scan vertices, "
            f"{reg.errors[k + 1]['seconds']:.1f} s{', graph' if reg.errors[k + 1].get('graph_used') else ''}"
            f"{', limbs turned ' + str(reg.errors[k + 1]['limbs_turned']) if reg.errors[k + 1].get('limbs_turned') else ''}"
            f"{', refit dropped' if refit_dropped else ''}"
            f"{f', dropped markers {dropped}' if dropped else ''})")
    rms = [p["rms"] for p in per_pose]
    shares = [p["share"] for p in per_pose]
    # The issue-16 bar: a pose is over it when its error exceeds 15% of its motion or 0.003,
    # whichever is larger (a pose that barely moves is held to the absolute bound).
    over = [p["frame"] for p in per_pose if p["rms"] > max(0.15 * p["motion"], 0.003)]
    out = {"vertices": ex.n_vertices, "markers": int(n_markers), "layout": layout,
           "marker_vertices": [int(i) for i in idx], "keep": keep, "jitter": jitter, "seed": seed,
           "max_share": float(np.max(shares)), "mean_share": float(np.mean(shares)), "over_bar": over,
           "dropped_markers": int(sum(len(p["rejected_markers"]) for p in per_pose)),
           "graph_frames": [p["frame"] for p in per_pose if p["fit"].get("graph_used")],
           "limb_frames": [p["frame"] for p in per_pose if p["fit"].get("limbs_turned")],
           "dropped_refit_frames": [p["frame"] for p in per_pose if p["refit_dropped"]],
           "register_seconds": seconds, "poses": per_pose, "mean_rms": float(np.mean(rms)),
           "max_rms": float(np.max(rms)), "bbox_side": side, "exact": bool(exact),
           "mean_floor": float(np.mean([p["floor"] for p in per_pose])),
           "mean_motion": float(np.mean([p["motion"] for p in per_pose])),
           "mean_roughness": float(np.mean([p["roughness"] for p in per_pose]))}
    log(f"  registration RMS mean {out['mean_rms']:.5f}, max {out['max_rms']:.5f} (worst pose "
        f"{100 * out['max_share']:.1f}% of its motion), floor {out['mean_floor']:.5f}, motion {out['mean_motion']:.4f}, "
        f"roughness {out['mean_roughness']:.5f}, {out['dropped_markers']} correct marker(s) dropped, "
        f"over max(15% of the motion, 0.003): {over or 'none'} ({seconds:.1f} s)")
    if crossval and frames is None:
        ctl = ex.controls
        original = run_crossval(ex, ctl)
        registered = run_crossval(ExampleSet(np.stack(back), faces, controls=ctl), ctl)
        # The registered model's predictions against the true poses (not against the
        # registered ones): what a user of the registered examples gets.
        vs_truth = float(np.mean([rms_error(p, ex.vertices[h], v0) for h, p in zip(registered.frames, registered.vertices)]))
        out["crossval"] = {"method": original.method, "original_mean_rms": original.mean_rms,
                           "registered_mean_rms": registered.mean_rms,
                           "ratio": registered.mean_rms / original.mean_rms,
                           "registered_vs_truth_mean_rms": vs_truth,
                           "ratio_vs_truth": vs_truth / original.mean_rms}
        log(f"  leave-one-out ({original.method}): originals {original.mean_rms:.5f}, "
            f"registered {registered.mean_rms:.5f} (ratio {out['crossval']['ratio']:.3f}); registered model "
            f"against the true poses {vs_truth:.5f} (ratio {out['crossval']['ratio_vs_truth']:.3f})")
    if robustness:
        out["robustness"] = _robustness(ex, idx, poses[0], scans[0], back[1], radius, side, fit_options, log)
    return out


def _robustness(ex: ExampleSet, idx: np.ndarray, f: int, scan, clean: np.ndarray, radius: float, side: float,
                fit_options: dict, log) -> dict:
    from .registration import register

    v0, faces, truth = ex.vertices[0], ex.faces, ex.vertices[f]
    geo = Geodesic(v0, faces)
    result = {"frame": f, "radius": radius}

    def split(pred: np.ndarray, near: np.ndarray) -> dict:
        far = ~near
        return {"near": rms_error(pred[near], truth[near], v0), "far": rms_error(pred[far], truth[far], v0),
                "clean_near": rms_error(clean[near], truth[near], v0), "clean_far": rms_error(clean[far], truth[far], v0),
                "near_vertices": int(near.sum())}

    # A wrong marker: the median-index marker moved across the bounding box.
    k = len(idx) // 2
    pts = truth[idx].copy()
    lo, hi = truth.min(0), truth.max(0)
    pts[k] = lo + hi - pts[k]
    reg = register((v0, faces), [scan], [(idx, pts)], include_template=False, **fit_options)
    pred = reg.transforms[0].inverse().apply(reg.examples.vertices[0])
    near = geo.distance([int(idx[k])], method="edges") < radius * side
    result["wrong_marker"] = {"vertex": int(idx[k]), **split(pred, near)}
    # A hole: scan triangles within radius·side/2 of the template vertex nearest the centroid
    # (the nose of the face, the horse's flank), markers there or not.
    centre_vertex = int(np.argmin(np.linalg.norm(v0 - v0.mean(0), axis=1)))
    sv, sf = _cut_hole(scan[0], scan[1], truth[centre_vertex], 0.5 * radius * side)
    reg = register((v0, faces), [(sv, sf)], [(idx, truth[idx])], include_template=False, **fit_options)
    pred = reg.transforms[0].inverse().apply(reg.examples.vertices[0])
    near = geo.distance([centre_vertex], method="edges") < radius * side
    result["hole"] = {"vertex": centre_vertex, "removed_faces": int(len(scan[1]) - len(sf)), **split(pred, near)}
    for what in ("wrong_marker", "hole"):
        r = result[what]
        log(f"  {what}: near {r['near']:.5f} (clean {r['clean_near']:.5f}), far {r['far']:.5f} "
            f"(clean {r['clean_far']:.5f})")
    return result


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sparsedeform.registration_eval", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default="../shared/data", help="folder of the example sets (default: %(default)s)")
    p.add_argument("--sets", default="horse-poses,face-poses", help="comma-separated set names (default: %(default)s)")
    p.add_argument("--markers", type=int, default=60, help="markers per scan (default: %(default)s)")
    p.add_argument("--keep", type=float, default=0.6, help="fraction of vertices the re-mesh keeps (default: %(default)s)")
    p.add_argument("--jitter", type=float, default=0.1, help="jitter in mean scan edge lengths (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="seed of the scans' jitter and of the marker layout (default: %(default)s)")
    p.add_argument("--marker-layout", choices=LAYOUTS, default="kmeans",
                   help="where the markers go: k-means centres, random vertices, geodesic farthest points (default: %(default)s)")
    p.add_argument("--frames", metavar="F,F,...", help="only these poses (default: every frame but 0; skips the leave-one-out)")
    p.add_argument("--no-crossval", action="store_true", help="skip the leave-one-out comparison")
    p.add_argument("--no-robustness", action="store_true", help="skip the wrong-marker and hole runs")
    p.add_argument("--exact", action="store_true",
                   help="register to the true pose meshes themselves (no re-meshing or jitter): the fitting's own error")
    p.add_argument("--stiffness", metavar="S,S,...",
                   help="the fitting's stiffness schedule, non-increasing (default: the core's)")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="a fitting option of sparsedeform.register (repeatable), e.g. graph_nodes=0")
    p.add_argument("--json", required=True, help="report to write")
    args = p.parse_args(argv)
    from .registration import parse_fit_option
    from .report import write_json

    fit_options = {}
    if args.stiffness:
        try:
            fit_options["stiffness"] = [float(x) for x in args.stiffness.split(",")]
        except ValueError:
            raise InputError(f"--stiffness {args.stiffness!r}: expected comma-separated numbers") from None
    for item in args.option:
        try:
            key, value = parse_fit_option(item)
        except InputError as e:
            raise InputError(f"--option {e}") from None
        fit_options[key] = value
    frames = None
    if args.frames:
        try:
            frames = [int(x) for x in args.frames.split(",")]
        except ValueError:
            raise InputError(f"--frames {args.frames!r}: expected comma-separated frame numbers") from None
    report = {"sets": {}, "fit_options": fit_options, "marker_layout": args.marker_layout}
    for name in [s.strip() for s in args.sets.split(",") if s.strip()]:
        path = Path(args.data) / f"{name}.npz"
        if not path.exists():
            raise InputError(f"{path}: not found")
        print(f"{name}:")
        report["sets"][name] = evaluate_set(load_examples(path), n_markers=args.markers, keep=args.keep,
                                            jitter=args.jitter, seed=args.seed, crossval=not args.no_crossval,
                                            robustness=not args.no_robustness, exact=args.exact,
                                            fit_options=fit_options, layout=args.marker_layout, frames=frames)
    write_json(args.json, report)
    print(f"written to {args.json}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
