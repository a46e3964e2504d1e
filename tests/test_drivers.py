"""Driving the model (§8): tracks, C3D, keyframes, marker mappings, IK, capture, animate CLI."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import sparsedeform as sd
from sparsedeform import tracks
from sparsedeform.animation import Animation, CaptureSettings, _lowpass, save_animation
from sparsedeform.errors import FormatError, InputError
from sparsedeform.skeleton import Skeleton
from sparsedeform.tracks import MarkerMapping
from sparsedeform.usd import usd_available

BONES = 60


def run(*args):
    p = subprocess.run([sys.executable, "-m", "sparsedeform.cli", *map(str, args)], capture_output=True, text=True)
    assert "Traceback" not in p.stderr, p.stderr
    return p


@pytest.fixture(scope="module")
def hand_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("hand")
    sd.generate_hand(out, resolution="small", n_track_frames=12)
    return out


@pytest.fixture(scope="module")
def model(hand_dir):
    return sd.Model.fit(hand_dir / "examples.npz", bones=BONES, align=False)


@pytest.fixture(scope="module")
def model_path(model, tmp_path_factory):
    path = tmp_path_factory.mktemp("model") / "hand.model"
    model.save(path)
    return path


@pytest.fixture(scope="module")
def track(hand_dir):
    return sd.load_track(hand_dir / "track.npz")


@pytest.fixture(scope="module")
def skeleton(hand_dir, model):
    return Skeleton.load(hand_dir / "skeleton.json", model)


def _random_track(n_frames=9, n_points=4, fps=120.0, seed=0, drop=0.0):
    rng = np.random.default_rng(seed)
    pos = (rng.normal(size=(n_frames, n_points, 3)) * 100).astype(np.float32).astype(np.float64)
    vis = rng.random((n_frames, n_points)) >= drop
    return sd.Track(np.where(vis[..., None], pos, np.nan), vis, fps, [f"mk{i}" for i in range(n_points)])


# ----------------------------------------------------------------------------- tracks


def test_c3d_round_trip_through_a_written_file(tmp_path):
    t = _random_track(drop=0.2, seed=3)
    assert not t.visible.all()
    path = tmp_path / "capture.c3d"
    tracks.save(path, t)
    back = tracks.load(path)
    assert back.fps == 120.0 and back.labels == t.labels
    np.testing.assert_array_equal(back.visible, t.visible)
    np.testing.assert_array_equal(back.positions[t.visible], t.positions[t.visible])  # float32 values: exact
    assert np.isnan(back.positions[~t.visible]).all()
    scaled = tracks.from_c3d(path, scale=0.001)
    np.testing.assert_allclose(scaled.positions[t.visible], 0.001 * t.positions[t.visible])


def test_c3d_errors_name_the_file(tmp_path):
    bad = tmp_path / "bad.c3d"
    bad.write_bytes(b"not a c3d file at all" * 10)
    with pytest.raises(FormatError, match="bad.c3d"):
        tracks.from_c3d(bad)
    with pytest.raises(FormatError, match="no such file"):
        tracks.from_c3d(tmp_path / "missing.c3d")
    with pytest.raises(FormatError, match="extension"):
        tracks.load(tmp_path / "track.txt")


def test_project_track_formats_round_trip(tmp_path):
    t = _random_track(drop=0.1)
    for ext in (".npz", ".csv"):
        tracks.save(tmp_path / f"t{ext}", t)
        back = tracks.load(tmp_path / f"t{ext}")
        np.testing.assert_array_equal(back.positions[t.visible], t.positions[t.visible])
        np.testing.assert_array_equal(back.visible, t.visible)


def test_resampling_preserves_key_frames():
    t = _random_track(n_frames=13, fps=120.0)
    down = tracks.resample(t, 30.0)
    assert down.n_frames == 4 and down.fps == 30.0 and down.labels == t.labels
    np.testing.assert_array_equal(down.positions, t.positions[::4])
    up = tracks.resample(t, 240.0)
    assert up.n_frames == 25
    np.testing.assert_array_equal(up.positions[::2], t.positions)
    # In-between samples lie on the cubic spline: for a cubic motion they are exact.
    times = np.arange(13) / 120.0
    cubic = np.stack([np.stack([times ** 3, times, 1 + 0 * times], axis=1)] * 2, axis=1)
    c = tracks.resample(sd.Track(cubic, np.ones((13, 2), bool), 120.0), 40.0)
    assert c.n_frames == 5
    np.testing.assert_array_equal(c.positions, cubic[::3])
    with pytest.raises(InputError, match="fps"):
        tracks.resample(t, 0.0)


def test_resampling_keeps_gaps_invisible():
    t = _random_track(n_frames=9, fps=60.0)
    vis = t.visible.copy()
    vis[4, 1] = False
    t = sd.Track(np.where(vis[..., None], t.positions, np.nan), vis, 60.0)
    up = tracks.resample(t, 120.0)
    assert not up.visible[7:10, 1].any() and up.visible[6, 1] and up.visible[10, 1]
    assert np.isfinite(up.positions[up.visible]).all()


def test_interpolating_keyframes_keeps_the_keys_exactly():
    rng = np.random.default_rng(1)
    keys = np.array([0, 7, 15, 30])
    pos = rng.normal(size=(4, 3, 3))
    keyed = np.ones((4, 3), bool)
    keyed[1:3, 2] = False  # point 2 keyed at frames 0 and 30 only
    t = tracks.interpolate(keys, pos, 30.0, key_visible=keyed, labels=["a", "b", "c"], n_frames=40)
    assert t.n_frames == 40 and t.visible.all()
    for i, f in enumerate(keys):
        np.testing.assert_array_equal(t.positions[f, keyed[i]], pos[i, keyed[i]])
    np.testing.assert_allclose(t.positions[15, 2], 0.5 * (pos[0, 2] + pos[3, 2]))  # two keys: linear
    np.testing.assert_array_equal(t.positions[35], t.positions[30])  # held after the last key
    with pytest.raises(InputError, match="increasing"):
        tracks.interpolate([0, 5, 5], pos[:3], 30.0)
    with pytest.raises(InputError, match="shape"):
        tracks.interpolate(keys, pos[:3], 30.0)
    nan = pos.copy()
    nan[2, 1, 0] = np.nan
    with pytest.raises(InputError, match="not finite"):
        tracks.interpolate(keys, nan, 30.0)


def test_marker_mapping_round_trip_and_errors(tmp_path):
    m = MarkerMapping(["a", "b", "c", "d"], ["a", "b", "x"], {"x": [0.0, 1.0, 2.0]})
    tracks.save_mapping(tmp_path / "m.json", m)
    back = tracks.load_mapping(tmp_path / "m.json")
    assert back.controls == m.controls and back.alignment == m.alignment
    np.testing.assert_array_equal(back.reference["x"], [0.0, 1.0, 2.0])
    with pytest.raises(InputError, match="'y'.*no reference"):
        MarkerMapping(["a", "b", "c"], ["a", "b", "y"])
    with pytest.raises(InputError, match="at least 3"):
        MarkerMapping(["a", "b", "c"], ["a", "b"])
    with pytest.raises(InputError, match="twice"):
        MarkerMapping(["a", "a"])
    with pytest.raises(InputError, match="'zz'.*not in the track"):
        MarkerMapping(["a", "zz"]).columns(["a", "b"], ["a", "zz"], "cap.c3d")
    (tmp_path / "bad.json").write_text('{"format": "other"}')
    with pytest.raises(FormatError, match="not a marker mapping"):
        tracks.load_mapping(tmp_path / "bad.json")


# ----------------------------------------------------------------------------- IK


def _bone_lengths(skeleton, controls):
    j = skeleton.joints
    return np.array([np.linalg.norm(controls[x["control"]] - controls[j[x["parent"]]["control"]])
                     for x in j if x["parent"] is not None])


def test_ik_reaches_a_reachable_target_on_the_hand(skeleton):
    assert skeleton.end_effectors == [0, 3, 7, 11, 15, 19]
    assert len(skeleton.internal_controls) == 14
    rest = skeleton.rest
    # A rigid motion of the whole rest skeleton plus a bent finger is reachable by construction.
    angle = 0.6
    rot = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    moved = (rest - rest[0]) @ rot.T + rest[0] + [0.01, -0.02, 0.03]
    targets = moved[skeleton.end_effectors]
    sol = skeleton.solve_ik(targets, method="dls")
    assert sol.max_error <= 1e-3 * skeleton.scale
    np.testing.assert_allclose(sol.controls[skeleton.end_effectors], targets, atol=1e-3 * skeleton.scale)
    np.testing.assert_allclose(_bone_lengths(skeleton, sol.controls), _bone_lengths(skeleton, rest), atol=1e-9)
    # The pose prior (the default with a Model's skeleton) reaches them too.
    assert skeleton.has_prior
    for method in ("prior", "prior_start"):
        sol = skeleton.solve_ik(targets, method=method)
        assert sol.max_error <= 1e-3 * skeleton.scale
        np.testing.assert_allclose(sol.controls[skeleton.end_effectors], targets, atol=1e-3 * skeleton.scale)


def test_the_pose_prior_reproduces_every_training_pose_from_its_effectors(model, skeleton):
    examples = model.example_controls
    ee = skeleton.end_effectors
    sol = skeleton.solve_ik(examples[:, ee])
    assert sol.controls.shape == examples.shape and (sol.max_error == 0).all()
    np.testing.assert_array_equal(sol.controls[:, ee], examples[:, ee])
    err = np.linalg.norm(sol.controls - examples, axis=2) / skeleton.scale
    # Controls whose residual leave-one-out kept are interpolated: exact up to examples that
    # show a chain's tip at one place with slightly different joints (their mean there).
    choices = skeleton.prior_choices
    assert {c for c, *_ in choices} == set(skeleton.internal_controls)
    kept = [c for c, _, _, width in choices if width > 0]
    if kept:
        assert err[:, kept].max() < 1e-4, err[:, kept].max(axis=0)
    # The others are a smooth fit: near the examples, still nearer than the rigid plain DLS.
    dls = skeleton.solve_ik(examples[:, ee], method="dls")
    dls_err = np.linalg.norm(dls.controls - examples, axis=2) / skeleton.scale
    assert err.mean() < 0.5 * dls_err.mean(), (err.mean(), dls_err.mean())


def test_the_pose_prior_keeps_far_and_absurd_targets_finite(skeleton):
    rest = skeleton.rest
    targets = rest[skeleton.end_effectors].copy()
    targets[2] = rest[0] + 20 * (rest[7] - rest[0])
    for t in (targets, np.where(np.arange(6)[:, None] == 3, 1e300, targets)):
        sol = skeleton.solve_ik(t)
        assert np.isfinite(sol.controls).all()
        assert np.linalg.norm(sol.controls - rest[0], axis=1).max() < 3 * skeleton.scale
    sol = skeleton.solve_ik(targets)
    dls = skeleton.solve_ik(targets, method="dls")
    assert abs(sol.max_error - dls.max_error) < 1e-3 * skeleton.scale  # as near as the rigid chain gets
    bare = Skeleton(skeleton.joints, skeleton.end_effectors, rest)
    assert not bare.has_prior and bare.solve_ik(targets).iterations > 0  # DLS without examples
    with pytest.raises(InputError, match="needs the training examples"):
        bare.solve_ik(targets, method="prior")
    with pytest.raises(InputError, match="unknown IK method"):
        skeleton.solve_ik(targets, method="magic")
    with pytest.raises(InputError, match=r"examples must have shape \(P, 20, 3\)"):
        Skeleton(skeleton.joints, skeleton.end_effectors, rest, examples=np.zeros((3, 19, 3)))


def test_suggested_skeleton_is_a_tree_rooted_at_the_first_effector(model, tmp_path):
    from sparsedeform.skeleton import suggest_skeleton

    ee = [3, 0, 7, 11, 15, 19]
    for metric in ("geodesic", "euclidean"):
        sk = suggest_skeleton(model, ee, metric=metric)
        parents = [j["parent"] for j in sk.joints]
        assert [j["control"] for j in sk.joints] == list(range(20))
        assert [c for c, p in enumerate(parents) if p is None] == [3]
        for c in range(20):  # every control reaches the root without a cycle
            seen, x = set(), c
            while parents[x] is not None:
                assert x not in seen
                seen.add(x)
                x = parents[x]
            assert x == 3
        assert sk.end_effectors == ee and sk.has_prior
        back = Skeleton.load(sk.save(tmp_path / f"{metric}.json"), model)
        assert back.joints == sk.joints and back.end_effectors == ee
        sol = sk.solve_ik(model.example_controls[5][ee])
        assert sol.max_error == 0 and np.isfinite(sol.controls).all()
    # Edge paths follow the fingers: each fingertip hangs from its own finger's controls.
    sk = suggest_skeleton(model, [0, 3, 7, 11, 15, 19])
    parents = [j["parent"] for j in sk.joints]
    assert parents[7] == 6 and parents[6] == 5 and parents[19] == 18
    with pytest.raises(InputError, match="out of range"):
        suggest_skeleton(model, [0, 20])
    with pytest.raises(InputError, match="twice"):
        suggest_skeleton(model, [0, 3, 0])
    with pytest.raises(InputError, match="needs the mesh"):
        suggest_skeleton(model.rest[model.controls], [0, 3])
    with pytest.raises(InputError, match="unknown skeleton metric"):
        suggest_skeleton(model, [0], metric="manhattan")


def test_cli_skeleton_suggest(hand_dir, model_path, tmp_path):
    out = tmp_path / "sk.json"
    r = run("skeleton", "suggest", str(hand_dir / "examples.npz"), "--end-effectors", "0,3,7,11,15,19", "-o", str(out))
    assert r.returncode == 0, r.stderr
    data = json.loads(out.read_text())
    assert data["format"] == "sparsedeform-skeleton" and data["end_effectors"] == [0, 3, 7, 11, 15, 19]
    assert [j["parent"] for j in data["joints"]][0] is None and len(data["labels"]) == 20
    r = run("skeleton", "suggest", str(model_path), "--end-effectors", "0,7", "--metric", "euclidean", "-o", str(out))
    assert r.returncode == 0, r.stderr
    r = run("skeleton", "suggest", str(hand_dir / "examples.npz"), "--end-effectors", "0,x", "-o", str(out))
    assert r.returncode != 0 and "comma-separated" in r.stderr


def test_ik_is_finite_and_nearest_on_an_unreachable_target(skeleton):
    rest = skeleton.rest
    targets = rest[skeleton.end_effectors].copy()
    targets[2] = rest[0] + 20 * (rest[7] - rest[0])  # the index tip, far beyond its reach
    sol = skeleton.solve_ik(targets, method="dls")
    assert np.isfinite(sol.controls).all()
    np.testing.assert_allclose(_bone_lengths(skeleton, sol.controls), _bone_lengths(skeleton, rest), atol=1e-9)
    # It got closer than where it started, and is stretched towards the target.
    assert np.linalg.norm(sol.controls[7] - targets[2]) < np.linalg.norm(rest[7] - targets[2])
    seq = skeleton.solve_ik(np.stack([targets, rest[skeleton.end_effectors]]), method="dls")
    assert seq.controls.shape == (2, 20, 3) and np.isfinite(seq.controls).all()
    assert seq.max_error[1] <= 1e-3 * skeleton.scale


def test_ik_bad_input_is_a_clear_error(skeleton, hand_dir, model, tmp_path):
    targets = skeleton.rest[skeleton.end_effectors]
    with pytest.raises(InputError, match=r"\(6, 3\)"):
        skeleton.solve_ik(targets[:5])
    nan = targets.copy()
    nan[3, 1] = np.nan
    with pytest.raises(InputError, match="non-finite IK target at index 3"):
        skeleton.solve_ik(nan)
    with pytest.raises(InputError, match="frame 1"):
        skeleton.solve_ik(np.stack([targets, nan]))
    with pytest.raises(InputError, match="damping"):
        skeleton.solve_ik(targets, damping=0.0)
    data = json.loads((hand_dir / "skeleton.json").read_text())
    data["joints"][5]["parent"] = 6
    data["joints"][6]["parent"] = 5
    with pytest.raises(InputError, match="cycle"):
        Skeleton.from_dict(data, model)
    data = json.loads((hand_dir / "skeleton.json").read_text())
    data["end_effectors"].append(42)
    with pytest.raises(InputError, match="end effector index 42"):
        Skeleton.from_dict(data, model)
    with pytest.raises(InputError, match="shape"):
        Skeleton.from_dict(json.loads((hand_dir / "skeleton.json").read_text()), np.zeros((20, 2)))
    (tmp_path / "s.json").write_text("{ nope")
    with pytest.raises(FormatError, match="not a JSON skeleton"):
        Skeleton.load(tmp_path / "s.json", model)


# ----------------------------------------------------------------------------- animate


def test_keyframe_animation_equals_synthesis(model, track):
    a = model.animate(track)
    np.testing.assert_array_equal(a.vertices, model.synthesize(track.positions))
    assert a.filled_frames.size == 0 and a.vertices_high is None


def test_ik_animation_reads_only_the_end_effectors(model, track, skeleton):
    full = model.animate(track, ik=skeleton)
    junk = track.positions.copy()
    junk[:, skeleton.internal_controls] = 1e3  # never read with IK
    same = model.animate(sd.Track(junk, track.visible, track.fps), ik=skeleton)
    np.testing.assert_array_equal(full.vertices, same.vertices)
    ee = skeleton.end_effectors
    six = model.animate(sd.Track(track.positions[:, ee], track.visible[:, ee], track.fps), ik=skeleton)
    np.testing.assert_array_equal(full.vertices, six.vertices)
    assert full.ik_max_error.max() <= 1e-3 * skeleton.scale
    np.testing.assert_allclose(full.controls[:, ee], track.positions[:, ee], atol=1e-3 * skeleton.scale)


def test_missing_marker_frames_synthesise(model, track):
    rng = np.random.default_rng(0)
    visible = rng.random(track.visible.shape) >= 0.15
    visible[3] = False  # a frame with every marker lost
    for fill in (np.nan, 0.0):  # capture files store lost markers as NaN or zero
        pos = np.where(visible[..., None], track.positions, fill)
        a = model.animate(sd.Track(pos, visible, track.fps), capture=True)
        assert a.n_frames == track.n_frames and np.isfinite(a.vertices).all()
        np.testing.assert_array_equal(a.filled_frames, np.flatnonzero(~visible.all(axis=1)))
        np.testing.assert_array_equal(a.filled, ~visible)
        clean = model.animate(track, capture=True)
        err = [sd.rms_error(x, y, model.rest) for x, y in zip(a.vertices, clean.vertices)]
        assert np.median(err) < 0.02 and max(err) < 0.1, err  # filled, not garbage
    with pytest.raises(InputError, match="--mode capture"):
        model.animate(sd.Track(pos, visible, track.fps))


def test_filling_is_exact_for_a_training_pose(model):
    ex = model.example_controls
    assert ex is not None and ex.shape == (14, 20, 3)
    visible = np.ones((1, 20), bool)
    visible[0, [5, 9, 13]] = False
    t = sd.Track(np.where(visible[..., None], ex[4:5], np.nan), visible, 30.0)
    a = model.animate(t, capture=CaptureSettings(beta=None, filter_hz=None, fill_damping=1e-8))
    np.testing.assert_allclose(a.controls[0], ex[4], atol=1e-3 * np.ptp(model.rest, axis=0).max())


def test_capture_alignment_undoes_a_rigid_motion(model, track):
    # Three markers rigid with the model's frame (say, on a glove's back) carry the motion.
    labels = [f"c{i}" for i in range(20)] + ["back1", "back2", "back3"]
    ref = {"back1": [0.0, 0.05, 0.08], "back2": [0.03, -0.02, 0.06], "back3": [-0.04, 0.0, 0.07]}
    mapping = MarkerMapping(labels[:20], ["back1", "back2", "back3"], ref)
    n = track.n_frames
    moved = np.empty((n, 23, 3))
    for f in range(n):
        a = 0.3 * f
        rot = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        pts = np.concatenate([track.positions[f], [ref["back1"], ref["back2"], ref["back3"]]])
        moved[f] = pts @ rot.T + [f * 0.1, 2.0, -1.0]
    order = np.r_[21, np.arange(20), 20, 22]  # the capture's column order differs from the controls'
    cap = sd.Track(moved[:, order], np.ones((n, 23), bool), track.fps, [labels[i] for i in order])
    settings = CaptureSettings(beta=None, mapping=mapping, filter_hz=None)
    a = model.animate(cap, capture=settings)
    np.testing.assert_allclose(a.controls, track.positions, atol=1e-9)
    missing = sd.Track(cap.positions, cap.visible, cap.fps, [x.replace("back2", "other") for x in cap.labels])
    with pytest.raises(InputError, match="'back2'.*not in the track"):
        model.animate(missing, capture=settings)


def test_zero_phase_filter_does_not_lag():
    fps = 30.0
    t = np.arange(120) / fps
    slow = np.sin(2 * np.pi * 1.0 * t)[:, None]
    jitter = 0.05 * np.random.default_rng(0).normal(size=slow.shape)
    out = _lowpass(slow + jitter, fps, 8.0)
    lags = range(-3, 4)
    corr = [np.dot(np.roll(out[:, 0], lag)[10:-10], slow[10:-10, 0]) for lag in lags]
    assert list(lags)[int(np.argmax(corr))] == 0
    assert np.std(out - slow) < 0.8 * jitter.std()
    # On the clean motion alone: neither delayed nor damped (a causal filter would lag).
    assert np.abs(_lowpass(slow, fps, 8.0) - slow)[10:-10].max() < 0.01


def test_with_beta_makes_a_copy(model):
    loose = model.with_beta(0.3)
    assert loose.beta == 0.3 and model.beta == 3.0
    assert sd.Model.from_bytes(loose.to_bytes()).beta == 0.3
    with pytest.raises(InputError, match="β"):
        model.with_beta(-1.0)


def test_vertices_high_is_written_when_present(tmp_path):
    v = np.zeros((2, 3, 3))
    v[:, 1, 0] = v[:, 2, 1] = 1
    a = Animation(vertices=v, faces=np.array([[0, 1, 2]]), controls=np.zeros((2, 1, 3)), fps=24.0,
                  filled_frames=np.zeros(0, int), filled=np.zeros((2, 1), bool), unaligned_frames=np.zeros(0, int),
                  vertices_high=np.ones((2, 5, 3)))
    save_animation(tmp_path / "a.npz", a)
    with np.load(tmp_path / "a.npz") as z:
        assert z["vertices_high"].shape == (2, 5, 3) and z["vertices"].shape == (2, 3, 3)


# ----------------------------------------------------------------------------- CLI


@pytest.mark.parametrize("fmt", ["npz", "obj", "ply", "usd"])
def test_cli_animate_formats(fmt, model_path, hand_dir, tmp_path, track):
    if fmt == "usd" and not usd_available():
        pytest.skip("usd-core is not installed")
    out = tmp_path / f"anim.{fmt}"
    p = run("animate", model_path, hand_dir / "track.npz", "-o", out, "--ik", hand_dir / "skeleton.json", "--format", fmt)
    assert p.returncode == 0, p.stderr
    assert "12 frames animated" in p.stdout and "IK:" in p.stdout
    model = sd.Model.load(model_path)
    want = model.animate(track, ik=Skeleton.load(hand_dir / "skeleton.json", model)).vertices
    if fmt == "npz":
        with np.load(out) as z:
            assert z["vertices"].shape == (12, 2880, 3)
            np.testing.assert_array_equal(z["vertices"], want)
    elif fmt == "usd":
        from pxr import Usd, UsdGeom

        stage = Usd.Stage.Open(str(out))
        points = UsdGeom.Mesh(stage.GetPrimAtPath("/mesh")).GetPointsAttr()
        assert points.GetNumTimeSamples() == 12 and stage.GetTimeCodesPerSecond() == track.fps
        np.testing.assert_allclose(np.asarray(points.Get(7)), want[7], atol=1e-6)
    else:
        files = sorted(tmp_path.glob(f"anim_*.{fmt}"))
        assert len(files) == 12
        v, _ = sd.load_mesh(files[7])
        np.testing.assert_allclose(v, want[7], atol=1e-12)


def test_cli_animate_capture_and_bad_input(model_path, hand_dir, tmp_path, track):
    vis = track.visible.copy()
    vis[2:5, 7] = False
    capture = tmp_path / "cap.c3d"
    labels = [f"mk{i}" for i in range(20)]
    tracks.save(capture, sd.Track(np.where(vis[..., None], track.positions, np.nan), vis, track.fps, labels))
    mapping = tmp_path / "map.json"
    tracks.save_mapping(mapping, MarkerMapping(labels, labels[:4]))
    out = tmp_path / "cap.npz"
    p = run("animate", model_path, capture, "-o", out, "--mode", "capture", "--markers", mapping)
    assert p.returncode == 0, p.stderr
    assert "3 frames had markers filled (2, 3, 4)" in p.stdout
    with np.load(out) as z:
        assert np.isfinite(z["vertices"]).all() and z["vertices"].shape[0] == 12
        assert z["filled"][:, 7].sum() == 3
    p = run("info", capture)
    assert p.returncode == 0 and "C3D capture: track: 12 frames of 20 points" in p.stdout and "3 missing" in p.stdout
    p = run("info", mapping)
    assert p.returncode == 0 and "marker mapping: 20 control markers, 4 alignment markers" in p.stdout
    p = run("animate", model_path, capture, "-o", out, "--mode", "capture", "--markers", mapping,
            "--fps", track.fps / 2)
    assert p.returncode == 0 and "6 frames animated" in p.stdout, p.stderr
    # Bad input: one-line errors, exit code 1, nothing written.
    for args, message in [
        (("--markers", mapping), "--mode capture"),
        (("--mode", "capture", "--markers", tmp_path / "none.json"), "no such marker mapping"),
        (("--format", "usd"), "extension"),
    ]:
        bad = tmp_path / "bad.npz"
        p = run("animate", model_path, capture, "-o", bad, *args)
        assert p.returncode == 1 and message in p.stderr, p.stderr
        assert not bad.exists()
    tracks.save_mapping(mapping, MarkerMapping(labels[:19] + ["elsewhere"], labels[:4]))
    p = run("animate", model_path, capture, "-o", out, "--mode", "capture", "--markers", mapping)
    assert p.returncode == 1 and "'elsewhere'" in p.stderr
    p = run("animate", model_path, capture, "-o", out)
    assert p.returncode == 1 and "--mode capture" in p.stderr
    p = run("animate", model_path, hand_dir / "track.npz", "-o", out, "--ik", hand_dir / "skeleton.json", "--damping", "0")
    assert p.returncode == 2 and "argument --damping: 0 is out of range (must be finite, > 0)" in p.stderr
    p = run("animate", model_path, hand_dir / "track.npz", "-o", out, "--ik", hand_dir / "examples.npz")
    assert p.returncode == 1 and "skeleton" in p.stderr


def test_usd_without_usd_core_is_a_clear_error(tmp_path, monkeypatch):
    from sparsedeform.usd import save_usd

    monkeypatch.setitem(sys.modules, "pxr", None)  # as if usd-core were not installed
    with pytest.raises(FormatError, match="usd-core"):
        save_usd(tmp_path / "a.usd", np.zeros((1, 3, 3)), np.array([[0, 1, 2]]), 30.0)
    assert not list(tmp_path.iterdir())
    with pytest.raises(FormatError, match="extension"):
        save_usd(tmp_path / "a.abc", np.zeros((1, 3, 3)), np.array([[0, 1, 2]]), 30.0)


# ----------------------------------------------------------------------------- acceptance script

SAMBA = Path(__file__).resolve().parents[2] / "shared" / "data" / "samba.npz"


def test_drive_eval_ik_on_the_hand(hand_dir, model, tmp_path):
    from sparsedeform.drive_eval import ik_eval, main

    r = ik_eval(hand_dir, model=model)
    assert r["frames"] == 12 and r["internal_controls"] == 14
    assert set(r["ik_methods"]) == {"prior", "prior_start", "dls"}
    for m in r["ik_methods"].values():
        assert m["end_effector_reach"]["frames_within_1e-3"] == 12 and m["end_effector_reach"]["max"] <= 1e-3
        # Six points leave the hidden joints to the IK: worse than 20 controls, but the same hand.
        assert r["all_controls_vs_truth"]["mean_vertex"] < m["ik_vs_truth"]["mean_vertex"] < 0.1
    # The examples' pose prior places the hidden joints nearer the truth than the plain DLS.
    prior, dls = r["ik_methods"]["prior"], r["ik_methods"]["dls"]
    assert prior["internal_control_error"]["mean"] < dls["internal_control_error"]["mean"]
    out = tmp_path / "drive.json"
    assert main(["--hand", str(hand_dir), "--bones", str(BONES), "-o", str(out)]) == 0
    assert json.loads(out.read_text())["ik"]["end_effectors"] == [0, 3, 7, 11, 15, 19]


@pytest.mark.skipif(not SAMBA.exists(), reason="../shared/data is not available")
def test_drive_eval_capture_on_samba():
    from sparsedeform.drive_eval import capture_eval

    r = capture_eval(SAMBA)
    for s in r["settings"].values():
        c = s["vs_clean_same_settings"]["noise_and_drop"]
        assert c["nan_frames"] == 0 and c["frames_out"] == r["frames"] == 175
        assert c["filled_frames"] == r["frames_with_drops"] > 0
        assert c["rms_mean"] < 0.02
    filtered = r["settings"]["capture_beta0.3_filter8hz"]["vs_clean_same_settings"]["noise_only"]["rms_mean"]
    assert filtered < r["settings"]["capture_beta0.3_nofilter"]["vs_clean_same_settings"]["noise_only"]["rms_mean"]


def test_animate_wrong_counts_are_clear_errors(model, track, skeleton):
    seven = sd.Track(track.positions[:, :7], track.visible[:, :7], track.fps)
    with pytest.raises(InputError, match="7 points per frame.*20"):
        model.animate(seven)
    with pytest.raises(InputError, match="or the skeleton's 6 end effectors"):
        model.animate(seven, ik=skeleton)
    labels = [f"c{i}" for i in range(20)]
    t = sd.Track(track.positions, track.visible, track.fps, labels)
    with pytest.raises(InputError, match="names 19 control markers"):
        model.animate(t, capture=CaptureSettings(mapping=MarkerMapping(labels[:19])))
    with pytest.raises(InputError, match="no labels"):
        model.animate(sd.Track(track.positions, track.visible, track.fps),
                      capture=CaptureSettings(mapping=MarkerMapping(labels)))
    with pytest.raises(InputError, match="beta"):
        CaptureSettings(beta=0.0)
