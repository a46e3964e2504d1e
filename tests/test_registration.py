"""Scan registration (§5): marker files, retiling, rigid + non-rigid fitting, the CLI, and the
acceptance on simulated scans of the shared data (skipped when it is absent)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import sparsedeform as sd
from sparsedeform.registration import check_mesh, mesh_defects

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


def tube(rings: int, around: int, length: float = 4.0, radius: float = 0.5):
    """A closed tube along x (two apex caps): (vertices, faces), manifold and watertight."""
    x = np.linspace(0.0, length, rings)
    a = 2 * np.pi * np.arange(around) / around
    v = np.stack([np.repeat(x, around), np.tile(radius * np.cos(a), rings), np.tile(radius * np.sin(a), rings)], 1)
    v = np.concatenate([v, [[-radius, 0, 0], [length + radius, 0, 0]]])
    idx = lambda i, j: i * around + j % around  # noqa: E731
    f = []
    for i in range(rings - 1):
        for j in range(around):
            f += [[idx(i, j), idx(i, j + 1), idx(i + 1, j + 1)], [idx(i, j), idx(i + 1, j + 1), idx(i + 1, j)]]
    s, e = len(v) - 2, len(v) - 1
    for j in range(around):
        f += [[s, idx(0, j + 1), idx(0, j)], [e, idx(rings - 1, j), idx(rings - 1, j + 1)]]
    return v, np.asarray(f)


def bend(v, length=4.0, angle=np.pi / 2):
    """Bend the x axis into an arc (about z), the caps carried rigidly."""
    r = length / angle
    x = np.clip(v[:, 0], 0, length)
    t = x / length * angle
    rr = r - v[:, 1]
    out = np.stack([rr * np.sin(t), r - rr * np.cos(t), v[:, 2]], 1)
    extra = v[:, 0] - x
    direction = np.where((v[:, 0] > length)[:, None], [np.cos(angle), np.sin(angle), 0.0], [1.0, 0.0, 0.0])
    return out + extra[:, None] * direction


def rotation(seed=0):
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def markers_of(truth, n=20):
    idx = np.linspace(0, len(truth) - 3, n).astype(np.int64)
    return idx, truth[idx]


def rms(a, b, side):
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1)))) / side


# --------------------------------------------------------------------------------------------
# Marker files


def test_marker_files_round_trip_and_bad_files(tmp_path):
    idx = np.array([3, 0, 17])
    pts = np.array([[0.1, 0.2, 0.3], [1.0 / 3.0, -2.0, 5e-12], [7.0, 8.0, 9.0]])
    sd.save_markers(tmp_path / "a.csv", idx, pts)
    got_idx, got_pts = sd.load_markers(tmp_path / "a.csv", 20)
    assert got_idx.tolist() == [3, 0, 17] and np.array_equal(got_pts, pts)

    def bad(text, match, n=20, error=sd.FormatError):
        p = tmp_path / "bad.csv"
        p.write_text(text)
        with pytest.raises(error, match=match):
            sd.load_markers(p, n)

    ok = "0,0,0,0\n1,1,0,0\n"
    bad(ok + "2,1,0\n", r"bad.csv:3: expected 4 fields")
    bad(ok + "x,1,0,0\n", r"not an integer")
    bad(ok + "2,1,a,0\n", r"not numbers")
    bad(ok + "2,1,nan,0\n", r"non-finite", error=sd.InputError)
    bad(ok + "20,1,0,0\n", r"vertex 20 is out of range \(the template has 20", error=sd.InputError)
    bad(ok + "-1,1,0,0\n", r"out of range", error=sd.InputError)
    bad(ok + "1,2,0,0\n", r"vertex 1 already has a marker on line 2", error=sd.InputError)
    bad("# comment\ntemplate_vertex,x,y,z\n" + ok, r"at least 3 markers", error=sd.InputError)
    with pytest.raises(sd.FormatError, match="not found"):
        sd.load_markers(tmp_path / "missing.csv")


# --------------------------------------------------------------------------------------------
# Registration


def test_registering_a_mesh_to_itself_is_the_identity():
    v, f = tube(16, 12)
    reg = sd.register((v, f), [(v, f)], [markers_of(v)], names=["same"])
    assert reg.examples.n_frames == 2 and reg.examples.names == ["template", "same"]
    assert np.array_equal(reg.examples.vertices[0], v)
    assert np.abs(reg.examples.vertices[1] - v).max() < 1e-9
    assert reg.errors[1]["rms_distance"] < 1e-9 and reg.errors[1]["matched"] == 1.0
    assert np.allclose(reg.transforms[1].rotation, np.eye(3))


def test_a_known_rigid_motion_is_recovered_across_tessellations():
    v, f = tube(16, 12)
    fine_v, fine_f = tube(31, 22)
    r, t = rotation(3), np.array([2.0, -1.0, 0.5])
    scan = (fine_v @ r.T + t, fine_f)
    reg = sd.register((v, f), [scan], [markers_of(v @ r.T + t)], include_template=False)
    assert np.allclose(reg.transforms[0].rotation, r.T, atol=1e-9)
    side = float(np.ptp(v, axis=0).max())
    # Only the tessellation differs: a 22-gon against a 12-gon is 1% of the radius.
    assert rms(reg.examples.vertices[0], v, side) < 2e-3
    # The detail mesh is the scan moved into the template's frame.
    assert np.allclose(reg.details[0][0], fine_v, atol=1e-9) and np.array_equal(reg.details[0][1], fine_f)


def test_a_smooth_bend_is_recovered():
    v, f = tube(25, 16)
    fine_v, fine_f = tube(49, 28)
    truth = bend(v)
    reg = sd.register((v, f), [(bend(fine_v), fine_f)], [markers_of(truth, 20)], include_template=False)
    side = float(np.ptp(v, axis=0).max())
    start = rms(reg.transforms[0].apply(v), reg.transforms[0].apply(truth), side)
    err = rms(reg.examples.vertices[0], reg.transforms[0].apply(truth), side)
    assert start > 0.1 and err < 1e-2, (start, err)
    assert reg.errors[0]["rms_distance"] < 1e-3


def test_the_stiffness_weights_come_from_the_intrinsic_delaunay_triangulation():
    # A tube whose ring 10 is turned by half a step and pulled within 0.01 of ring 11: a band
    # of obtuse slivers, whose own cotangent weights are negative (clamped) or huge. By default
    # the stiffness takes its edges and weights from the intrinsic Delaunay triangulation
    # (flipped diagonals, all weights non-negative); `intrinsic_weights=False` keeps the
    # mesh's own. Both recover the bend; they are different fits.
    assert sd.registration.FIT_DEFAULTS["intrinsic_weights"] is True
    v, f = tube(21, 16)
    a = 2 * np.pi * (np.arange(16) + 0.5) / 16
    v[160:176] = np.stack([np.full(16, v[176, 0] - 0.01), 0.5 * np.cos(a), 0.5 * np.sin(a)], 1)
    fine_v, fine_f = tube(41, 30)
    truth = bend(v)
    side = float(np.ptp(v, axis=0).max())
    fits = {}
    for iw in (True, False):
        reg = sd.register((v, f), [(bend(fine_v), fine_f)], [markers_of(truth, 12)], include_template=False,
                          intrinsic_weights=iw)
        fits[iw] = reg.examples.vertices[0]
        assert rms(fits[iw], reg.transforms[0].apply(truth), side) < 0.03, iw
    assert not np.allclose(fits[True], fits[False], atol=1e-6)


def test_bad_input_is_reported():
    v, f = tube(8, 8)
    m = markers_of(v, 5)
    with pytest.raises(sd.InputError, match="2 scans but 1 marker sets"):
        sd.register((v, f), [(v, f), (v, f)], [m])
    with pytest.raises(sd.InputError, match="vertex 999 is out of range"):
        sd.register((v, f), [(v, f)], [(np.array([0, 1, 999]), v[:3])])
    with pytest.raises(sd.InputError, match="two markers"):
        sd.register((v, f), [(v, f)], [(np.array([0, 1, 1]), v[:3])])
    with pytest.raises(sd.InputError, match="non-finite"):
        sd.register((v, f), [(v, f)], [(np.array([0, 1, 2]), np.array([[0, 0, 0], [1, 1, np.nan], [2, 0, 0.0]]))])
    with pytest.raises(sd.InputError, match="unknown fitting option"):
        sd.register((v, f), [(v, f)], [m], stifness=[1.0])
    with pytest.raises(sd.InputError, match="stiffness"):
        sd.register((v, f), [(v, f)], [m], stiffness=[1.0, -1.0])
    # Collinear markers leave the rotation undetermined.
    line = (np.array([0, 1, 2]), np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0.0]]))
    with pytest.raises(sd.InputError, match="scan scan0: .*collinear"):
        sd.register((v, f), [(v, f)], [line])


def test_non_manifold_and_degenerate_meshes():
    v, f = tube(8, 8)
    # A fin on edge (0, 1): a third triangle there.
    nv = np.concatenate([v, [[0.0, 2.0, 2.0]]])
    nf = np.concatenate([f, [[0, 1, len(v)]]])
    d = mesh_defects(nv, nf)
    assert d["non_manifold_edges"].tolist() == [[0, 1]]
    with pytest.raises(sd.InputError, match=r"template \(template\) is not edge-manifold: 1 edge.*vertices 0 and 1"):
        sd.register((nv, nf), [(v, f)], [markers_of(v, 5)])
    # A non-manifold scan still registers: hits there are rejected, and it is reported.
    reg = sd.register((v, f), [(nv, nf)], [markers_of(v, 5)], include_template=False)
    assert reg.errors[0]["scan_defects"]["non_manifold_edges"] == 1
    assert np.abs(reg.examples.vertices[0] - v).max() < 1e-6
    flat = v.copy()
    flat[f[3, 0]] = flat[f[3, 1]]
    with pytest.raises(sd.InputError, match="zero-area"):
        check_mesh(flat, f, "the template")


def test_a_hole_and_a_wrong_marker_stay_local():
    v, f = tube(41, 24, length=8.0)
    fine_v, fine_f = tube(61, 30, length=8.0)
    side = float(np.ptp(v, axis=0).max())
    idx = np.linspace(0, len(v) - 3, 30).astype(np.int64)
    clean = sd.register((v, f), [(fine_v, fine_f)], [(idx, v[idx])], include_template=False).examples.vertices[0]
    # A hole near x = 6 (no marker closer than it is wide) and a wrong marker near x = 2.
    centre = fine_v[fine_f].mean(1)
    keep = np.linalg.norm(centre - [6.0, 0.5, 0.0], axis=1) > 0.4
    holed = (fine_v, fine_f[keep])
    pts = v[idx].copy()
    k = int(np.argmin(np.abs(v[idx, 0] - 2.0)))
    pts[k] += [0.0, 0.0, 1.5]
    for scan, markers, where in [(holed, (idx, v[idx]), np.array([6.0, 0.5, 0.0])), ((fine_v, fine_f), (idx, pts), v[idx[k]])]:
        got = sd.register((v, f), [scan], [markers], include_template=False).examples.vertices[0]
        far = np.linalg.norm(v - where, axis=1) > 2.0
        # Far from the defect the fit is as good as the clean one, to 3e-4 of the side (the
        # wrong marker, 3 radii off and kept here, reaches 2e-4 beyond 2 units through the
        # long, stiff point-to-plane ICP; its near error is 0.026); near it, it is worse.
        assert rms(got[far], v[far], side) < 1.1 * rms(clean[far], v[far], side) + 3e-4
        assert rms(got[~far], v[~far], side) < 0.05


def test_a_marker_thrown_far_off_is_dropped_and_reported():
    v, f = tube(41, 24, length=8.0)
    fine_v, fine_f = tube(61, 30, length=8.0)
    truth, fine_truth = bend(v, length=8.0), bend(fine_v, length=8.0)
    side = float(np.ptp(v, axis=0).max())
    idx = np.linspace(0, len(v) - 3, 30).astype(np.int64)
    pts = truth[idx].copy()
    k = 11
    pts[k] = truth.min(0) + truth.max(0) - pts[k]
    reg = sd.register((v, f), [(fine_truth, fine_f)], [(idx, pts)], include_template=False)
    assert reg.errors[0]["rejected_markers"] == [int(idx[k])]
    kept = sd.register((v, f), [(fine_truth, fine_f)], [(idx, pts)], include_template=False, marker_stretch=0.0)
    assert kept.errors[0]["rejected_markers"] == []
    got = reg.transforms[0].inverse().apply(reg.examples.vertices[0])
    bad = kept.transforms[0].inverse().apply(kept.examples.vertices[0])
    assert rms(got, truth, side) < 0.5 * rms(bad, truth, side)
    clean = sd.register((v, f), [(fine_truth, fine_f)], [(idx, truth[idx])], include_template=False)
    assert clean.errors[0]["rejected_markers"] == []
    with pytest.raises(sd.InputError, match="wrong-marker factor"):
        sd.register((v, f), [(fine_truth, fine_f)], [(idx, pts)], include_template=False, wrong_marker_factor=-1.0)
    with pytest.raises(sd.InputError, match="marker stretch"):
        sd.register((v, f), [(fine_truth, fine_f)], [(idx, pts)], include_template=False, marker_stretch=float("nan"))


def test_surface_distances_of_points_to_a_mesh():
    from sparsedeform import _core
    from sparsedeform.errors import InputError

    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    f = np.array([[0, 1, 2]])
    # Above the interior, beyond an edge's end (nearest: a vertex), beside the hypotenuse.
    q = np.array([[0.2, 0.2, 0.5], [2.0, 0, 0], [-1.0, -1, 0], [1.0, 1, 0]])
    np.testing.assert_allclose(_core.surface_distances(v, f, q), [0.5, 1.0, np.sqrt(2), np.sqrt(0.5)], atol=1e-12)
    bad = q.copy()
    bad[2, 1] = np.nan
    with pytest.raises(InputError, match="query point"):
        _core.surface_distances(v, f, bad)


def test_local_roughness_is_zero_for_affine_maps_and_sees_jitter():
    from sparsedeform.registration_eval import local_roughness

    v, f = tube(24, 16)
    side = float(np.max(v.max(0) - v.min(0)))
    a = rotation(3) @ np.diag([1.5, 0.7, 1.2])
    assert local_roughness(v, v @ a.T + [3.0, -1.0, 2.0], f) < 1e-12
    # A flat sheet (every neighbourhood planar: the normal column is undetermined), in units
    # far from 1: still exact.
    g = np.stack(np.meshgrid(np.arange(12.0), np.arange(9.0)), -1).reshape(-1, 2) * 1e3
    gv = np.c_[g, np.zeros(len(g))]
    gf = np.array([[i * 12 + j, i * 12 + j + 1, (i + 1) * 12 + j + 1] for i in range(8) for j in range(11)]
                  + [[i * 12 + j, (i + 1) * 12 + j + 1, (i + 1) * 12 + j] for i in range(8) for j in range(11)])
    assert local_roughness(gv, gv @ a.T, gf) < 1e-12
    # A smooth bend is second order in the mesh size: a finer tube is much smoother.
    coarse = local_roughness(v, bend(v), f)
    vf, ff = tube(48, 32)
    assert 0.0 < local_roughness(vf, bend(vf), ff) < 0.5 * coarse
    # One vertex moved by d along the surface: the miss at it is d, at its 2-ring neighbours
    # a fraction of d; the RMS is between d/sqrt(n) and a few times that.
    d = 0.05
    jittered = v.copy()
    jittered[100, 0] += d
    r = local_roughness(v, jittered, f)
    assert d / side / np.sqrt(len(v)) <= r < 4 * d / side / np.sqrt(len(v))


def test_retiling_gives_a_smooth_manifold_low_res_template():
    v, f = tube(41, 32)
    rv, rf = sd.retile(v, f, 400)
    assert 300 <= len(rv) <= 450
    check_mesh(rv, rf, "the retiled tube")
    assert mesh_defects(rv, rf)["boundary_edges"] == 0
    # Still the tube: every retiled vertex near radius 0.5 along the body.
    body = (rv[:, 0] > 0.3) & (rv[:, 0] < 3.7)
    assert np.abs(np.linalg.norm(rv[body, 1:], axis=1) - 0.5).max() < 0.05
    with pytest.raises(sd.InputError, match="at least 4"):
        sd.retile(v, f, 2)
    # Registration with retiling: markers move to the nearest retiled vertex.
    reg = sd.register((v, f), [(bend(v), f)], [markers_of(bend(v), 20)], retile_vertices=400)
    assert reg.examples.n_vertices == reg.template.n_vertices == reg.examples.vertices.shape[1]
    assert reg.template.n_vertices < len(v)
    assert len(reg.details) == 2 and reg.details[0][0].shape == v.shape
    assert all(e["rms_distance"] < 2e-3 for e in reg.errors)


# --------------------------------------------------------------------------------------------
# The command line


def run(*args):
    p = subprocess.run([sys.executable, "-m", "sparsedeform.cli", *map(str, args)], capture_output=True, text=True)
    assert "Traceback" not in p.stderr, p.stderr
    return p


def test_cli_register_writes_examples_errors_and_details(tmp_path):
    v, f = tube(16, 12)
    fine_v, fine_f = tube(31, 22)
    sd.save_mesh(tmp_path / "template.obj", v, f)
    (tmp_path / "markers").mkdir()
    for name, scan in [("bent", bend(fine_v)), ("moved", fine_v @ rotation(1).T + 1.0)]:
        sd.save_mesh(tmp_path / f"{name}.ply", scan, fine_f)
        truth = bend(v) if name == "bent" else v @ rotation(1).T + 1.0
        sd.save_markers(tmp_path / "markers" / f"{name}.csv", *markers_of(truth))
    out = tmp_path / "examples.npz"
    p = run("register", tmp_path / "template.obj", tmp_path / "bent.ply", tmp_path / "moved.ply",
            "--markers", tmp_path / "markers", "-o", out, "--details", tmp_path / "details")
    assert p.returncode == 0, p.stderr
    ex = sd.load_examples(out)
    assert ex.n_frames == 3 and ex.names == ["template", "bent", "moved"] and np.array_equal(ex.faces, f)
    import json

    report = json.loads(out.with_suffix(".json").read_text())
    assert [e["name"] for e in report["fit"]] == ["template", "bent", "moved"]
    assert report["max_rms_distance"] < 2e-3
    assert sorted(x.name for x in (tmp_path / "details").iterdir()) == ["bent.ply", "moved.ply", "template.ply"]
    # A scan without its marker file: a one-line error, nothing written.
    (tmp_path / "markers" / "moved.csv").unlink()
    out2 = tmp_path / "other.npz"
    p = run("register", tmp_path / "template.obj", tmp_path / "moved.ply", "--markers", tmp_path / "markers", "-o", out2)
    assert p.returncode == 1 and "no marker file for scan 'moved'" in p.stderr and not out2.exists()


def test_cli_register_options_are_the_python_keywords(tmp_path):
    # `--option KEY=VALUE` reaches the fit as the keyword does: the CLI's examples are the
    # Python call's, and differ from the default fit's; bad keys and values are usage errors.
    v, f = tube(16, 12)
    fine_v, fine_f = tube(31, 22)
    sd.save_mesh(tmp_path / "template.obj", v, f)
    (tmp_path / "markers").mkdir()
    sd.save_mesh(tmp_path / "bent.ply", bend(fine_v), fine_f)
    sd.save_markers(tmp_path / "markers" / "bent.csv", *markers_of(bend(v)))
    fast = dict(stiffness=[10.0, 3.0, 1.0], point_to_plane=0.0, start_shape=False, graph_nodes=0)
    want = sd.register(tmp_path / "template.obj", [tmp_path / "bent.ply"], tmp_path / "markers", **fast).examples.vertices
    out = tmp_path / "fast.npz"
    p = run("register", tmp_path / "template.obj", tmp_path / "bent.ply", "--markers", tmp_path / "markers", "-o", out,
            "--stiffness", "10,3,1", "--option", "point_to_plane=0", "--option", "start_shape=false",
            "--option", "graph_nodes=0")
    assert p.returncode == 0, p.stderr
    got = sd.load_examples(out).vertices
    default = sd.register(tmp_path / "template.obj", [tmp_path / "bent.ply"], tmp_path / "markers").examples.vertices
    assert np.array_equal(got, want) and not np.array_equal(got, default)
    base = ["register", tmp_path / "template.obj", tmp_path / "bent.ply", "--markers", tmp_path / "markers",
            "-o", tmp_path / "bad.npz"]
    for option, message in [("stifness=1", "'stifness' is not a fitting option"), ("start_shape=maybe", "takes true or false"),
                            ("graph_nodes=1.5", "takes an integer"), ("point_to_plane=nan", "must be finite"),
                            ("point_to_plane", "expected KEY=VALUE")]:
        p = run(*base, "--option", option)
        assert p.returncode == 2 and message in p.stderr and "argument --option" in p.stderr, (option, p.stderr)
    p = run(*base, "--stiffness", "3,1", "--option", "stiffness=3,1")
    assert p.returncode == 1 and "give the stiffness once" in p.stderr
    assert not (tmp_path / "bad.npz").exists()


# --------------------------------------------------------------------------------------------
# Acceptance on the shared data (simulated scans)


@pytest.mark.skipif(not (SHARED / "horse-poses.npz").exists(), reason="shared data absent")
def test_simulated_horse_scans_register_close_to_the_truth():
    from sparsedeform.registration_eval import evaluate_set

    ex = sd.load_examples(SHARED / "horse-poses.npz")
    r = evaluate_set(ex, n_markers=60, frames=[1, 6], crossval=False, robustness=False, log=lambda *_: None)
    v0 = ex.vertices[0]
    for pose in r["poses"]:
        truth = ex.vertices[pose["frame"]]
        rigid = sd.rigid_align(v0, truth).apply(v0)
        # Far below the best rigid fit of frame 0 and within 1% of the bbox (measured 0.72%, 0.64%).
        assert pose["rms"] < 0.15 * sd.rms_error(rigid, truth, v0)
        assert pose["rms"] < 0.01
        # The floor (true vertices to their simulated scan: the jitter) is far below the error:
        # what is left is sliding along the surface, not distance to it.
        assert 0.0 < pose["floor"] < 0.2 * pose["rms"]


@pytest.mark.skipif(not (SHARED / "horse-poses.npz").exists(), reason="shared data absent")
def test_exact_scans_isolate_the_fitting_error():
    from sparsedeform.registration_eval import evaluate_set

    ex = sd.load_examples(SHARED / "horse-poses.npz")
    r = evaluate_set(ex, n_markers=60, frames=[1], crossval=False, robustness=False, exact=True, log=lambda *_: None)
    pose = r["poses"][0]
    # The true pose is its own scan: no floor, and the registration slides as much as on the simulated scan (measured 0.72%, 0.72% there).
    assert r["exact"] and pose["floor"] < 1e-6 and pose["scan_vertices"] == ex.n_vertices
    assert 0.001 < pose["rms"] < 0.01


def test_registration_eval_rejects_a_malformed_stiffness(tmp_path):
    from sparsedeform.registration_eval import main

    with pytest.raises(sd.InputError, match="--stiffness"):
        main(["--data", str(tmp_path), "--sets", "horse-poses", "--stiffness", "10,soft", "--json", str(tmp_path / "r.json")])
    assert not (tmp_path / "r.json").exists()


# --------------------------------------------------------------------------------------------
# Issue 16: marker guidance, layouts, articulation


def test_suggest_markers_spreads_points_deterministically_and_refuses_bad_counts(tmp_path):
    from sparsedeform.registration import suggest_markers

    v, f = tube(41, 12, length=8.0)
    idx, pts = suggest_markers((v, f), 6)
    assert idx.dtype == np.int64 and len(set(idx.tolist())) == 6 and np.array_equal(pts, v[idx])
    again, _ = suggest_markers((v, f), 6)
    assert np.array_equal(idx, again)
    # Extremities first: the first two are at the tube's two ends (at least its length apart).
    assert abs(pts[0, 0] - pts[1, 0]) >= 8.0 - 1e-9
    # Spread: no two suggestions closer than a quarter of the even spacing along the tube.
    d = np.linalg.norm(pts[:, None] - pts[None], axis=2) + np.eye(6) * 1e9
    assert d.min() > 0.25 * 9.0 / 6
    for bad in (2, len(v) + 1, 3.5, True):
        with pytest.raises(sd.InputError, match="suggest markers"):
            suggest_markers((v, f), bad)
    sd.save_mesh(tmp_path / "t.obj", v, f)
    p = run("register", "--suggest-markers", 6, tmp_path / "t.obj")
    assert p.returncode == 0, p.stderr
    lines = [ln for ln in p.stdout.splitlines() if not ln.startswith("#")]
    assert [int(ln.split(",")[0]) for ln in lines] == idx.tolist()
    # The printed lines are a marker file (the user replaces the coordinates with the scan's).
    (tmp_path / "m.csv").write_text(p.stdout)
    got_idx, got_pts = sd.load_markers(tmp_path / "m.csv", len(v))
    assert np.array_equal(got_idx, idx) and np.allclose(got_pts, pts, atol=1e-6)
    p = run("register", "--suggest-markers", 6, tmp_path / "t.obj", tmp_path / "t.obj")
    assert p.returncode == 1 and "only the template" in p.stderr
    p = run("register", tmp_path / "t.obj")
    assert p.returncode == 1 and "--suggest-markers" in p.stderr


def test_marker_layouts_are_deterministic_distinct_and_checked():
    from sparsedeform.registration_eval import marker_layout

    v, f = tube(41, 12, length=8.0)
    for layout in ("kmeans", "random", "farthest"):
        a, b = marker_layout(v, f, 20, layout, seed=3), marker_layout(v, f, 20, layout, seed=3)
        assert np.array_equal(a, b) and len(set(a.tolist())) == 20 and a.min() >= 0 and a.max() < len(v)
    assert not np.array_equal(marker_layout(v, f, 20, "random", 1), marker_layout(v, f, 20, "random", 2))
    with pytest.raises(sd.InputError, match="unknown marker layout"):
        marker_layout(v, f, 20, "grid")
    with pytest.raises(sd.InputError, match="3 to"):
        marker_layout(v, f, 2, "random")


def jointed(v, joint, angle):
    """The tube's part beyond x = joint turned rigidly by ``angle`` about z through the joint."""
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    out = v.copy()
    far = v[:, 0] > joint
    out[far] = (v[far] - [joint, 0, 0]) @ rot.T + [joint, 0, 0]
    return out


def test_a_limb_turned_by_ninety_degrees_keeps_every_correct_marker_and_registers():
    # A tube bent rigidly at a joint by 90° (a limb), markers on both halves: no correct marker
    # is dropped (the straight-line tests saw the turned half as wrong), and the registration
    # follows the turn (the linear thin-plate stage sheared it).
    v, f = tube(61, 16, length=8.0, radius=0.4)
    fine_v, fine_f = tube(91, 24, length=8.0, radius=0.4)
    truth, fine_truth = jointed(v, 4.0, np.pi / 2), jointed(fine_v, 4.0, np.pi / 2)
    side = float(np.ptp(v, axis=0).max())
    idx = np.linspace(0, len(v) - 3, 24).astype(np.int64)
    reg = sd.register((v, f), [(fine_truth, fine_f)], [(idx, truth[idx])], include_template=False, graph_nodes=200)
    assert reg.errors[0]["rejected_markers"] == []
    got = reg.transforms[0].inverse().apply(reg.examples.vertices[0])
    motion = rms(sd.rigid_align(v, truth).apply(v), truth, side)
    assert rms(got, truth, side) < 0.1 * motion, (rms(got, truth, side), motion)
    # Thrown across the bounding box, one marker is caught and only it (with markers this
    # dense on a tube of this girth, every one of them is; see docs/registration-results.md).
    pts = truth[idx].copy()
    pts[9] = truth.min(0) + truth.max(0) - pts[9]
    reg = sd.register((v, f), [(fine_truth, fine_f)], [(idx, pts)], include_template=False)
    assert reg.errors[0]["rejected_markers"] == [int(idx[9])]


def test_the_graph_start_is_taken_when_it_lies_closer_to_the_scan():
    # Markers on the first half and on a short stretch just past a 90° joint: the linear
    # start shears the rest of the turned half off the scan, the graph carries it, so the
    # graph's start is taken and the fit ends closer to the truth than with graph_nodes=0.
    # On the unmoved tube the linear start is exact and is kept.
    v, f = tube(41, 12, length=8.0, radius=0.4)
    fine_v, fine_f = tube(61, 18, length=8.0, radius=0.4)
    truth, fine_truth = jointed(v, 4.0, np.pi / 2), jointed(fine_v, 4.0, np.pi / 2)
    side = float(np.ptp(v, axis=0).max())
    ring_x = np.linspace(0.0, 8.0, 41)
    rings = [i for i in range(41) if ring_x[i] < 3.5][::5] + [i for i in range(41) if 4.4 <= ring_x[i] < 5.0][::2]
    idx = np.asarray([i * 12 + j * 3 for i in rings for j in range(4)], dtype=np.int64)
    # The start shows after a short point-to-point ICP (the schedule before the converged
    # one); the default's long point-to-plane ICP brings even the sheared start back onto this
    # clean tube (0.0068 against 0.0075), so it is checked for its choice and its end.
    short = dict(stiffness=[10, 3, 1, 0.3, 0.1, 0.03], point_to_plane=0.0, start_shape=False)
    got = {}
    for nodes in (200, 0):
        reg = sd.register((v, f), [(fine_truth, fine_f)], [(idx, truth[idx])], include_template=False, graph_nodes=nodes, **short)
        got[nodes] = (rms(reg.transforms[0].inverse().apply(reg.examples.vertices[0]), truth, side), reg.errors[0]["graph_used"])
    assert got[200][1] and not got[0][1]
    assert got[200][0] < 0.7 * got[0][0], got
    reg = sd.register((v, f), [(fine_truth, fine_f)], [(idx, truth[idx])], include_template=False)
    full = rms(reg.transforms[0].inverse().apply(reg.examples.vertices[0]), truth, side)
    assert reg.errors[0]["graph_used"] and full < 0.01, (full, got)
    reg = sd.register((v, f), [(fine_v, fine_f)], [(idx, v[idx])], include_template=False)
    assert reg.errors[0]["graph_used"] is False


def test_an_unmarked_end_left_off_the_scan_is_turned_and_reported():
    # The tube's last quarter turned by 110°, markers only before it: without the limb search
    # the end sticks out straight, off the scan; with it (the default) the end is turned onto
    # the scan and the errors say so. limb_search is a checked fitting option.
    v, f = tube(41, 12, length=8.0, radius=0.4)
    fine_v, fine_f = tube(61, 18, length=8.0, radius=0.4)
    angle = np.radians(110)
    truth, fine_truth = jointed(v, 6.0, angle), jointed(fine_v, 6.0, angle)
    side = float(np.ptp(v, axis=0).max())
    ring_x = np.linspace(0.0, 8.0, 41)
    idx = np.asarray([i * 12 + j * 3 for i in range(0, 41, 4) if ring_x[i] < 5.5 for j in range(4)], dtype=np.int64)
    err, turned = {}, {}
    for search in (0, 120):
        reg = sd.register((v, f), [(fine_truth, fine_f)], [(idx, truth[idx])], include_template=False, limb_search=search)
        err[search] = rms(reg.transforms[0].inverse().apply(reg.examples.vertices[0]), truth, side)
        turned[search] = (reg.errors[0]["limbs_turned"], reg.errors[0]["limbs_tried"])
        assert reg.errors[0]["rejected_markers"] == []
    assert turned == {0: (0, 0), 120: (1, 1)}
    assert err[120] < 0.35 * err[0], err
    with pytest.raises(sd.InputError, match="limb search"):
        sd.register((v, f), [(fine_truth, fine_f)], [(idx, truth[idx])], include_template=False, limb_search=200)
