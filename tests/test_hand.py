"""Tests of the built-in demo data: the procedural hand of ``sparsedeform.hand``."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from sparsedeform import hand as hand_module
from sparsedeform.errors import InputError
from sparsedeform.formats import load_examples, load_track
from sparsedeform.geometry import loop_subdivide
from sparsedeform.hand import HandData, generate_hand, lbs_fit_error

N_FRAMES = 10
# The relaxed marching-cubes meshes reach about 25 degrees; slivers would be far below this.
MIN_ANGLE_DEG = 20.0
# The poses must be clearly out of reach of linear blend skinning (0.35 % measured).
LBS_MARGIN = 0.003
FILES = {"examples.npz", "details.npz", "skeleton.json", "track.npz", "truth.npz", "README.txt"}
LABELS = ("palm_center", "thumb_mcp", "thumb_ip", "thumb_tip") + tuple(
    f"{f}_{j}" for f in ("index", "middle", "ring", "pinky") for j in ("mcp", "pip", "dip", "tip"))


@pytest.fixture(scope="module")
def out_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("hand")


@pytest.fixture(scope="module")
def hand(out_dir) -> HandData:
    return generate_hand(out_dir, seed=0, resolution="small", n_track_frames=N_FRAMES)


def _array_fields(data):
    return {f.name: getattr(data, f.name) for f in dataclasses.fields(data)
            if isinstance(getattr(data, f.name), np.ndarray)}


def _vertex_normals(vertices, faces):
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(n, faces[:, k], fn)
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def _min_angle_deg(vertices, faces):
    tri = vertices[faces]
    worst = np.inf
    for k in range(3):
        u = tri[:, (k + 1) % 3] - tri[:, k]
        w = tri[:, (k + 2) % 3] - tri[:, k]
        cos = np.sum(u * w, 1) / (np.linalg.norm(u, axis=1) * np.linalg.norm(w, axis=1))
        worst = min(worst, np.degrees(np.arccos(np.clip(cos, -1, 1))).min())
    return worst


def test_same_seed_same_arrays_and_other_seed_other_track(hand):
    again = generate_hand(None, seed=0, resolution="small", n_track_frames=N_FRAMES)
    for name, value in _array_fields(hand).items():
        assert np.array_equal(value, getattr(again, name)), name
    assert again.example_names == hand.example_names and again.skeleton == hand.skeleton

    other = generate_hand(None, seed=1, resolution="small", n_track_frames=N_FRAMES)
    # The rest geometry is fixed; the seed drives the track, the jitter and the crease details.
    assert np.array_equal(other.rest_vertices, hand.rest_vertices)
    assert not np.allclose(other.tracks, hand.tracks)
    assert not np.allclose(other.example_vertices_high, hand.example_vertices_high)


def test_sizes(hand):
    assert 2000 <= len(hand.rest_vertices) <= 3500
    assert len(hand.example_names) == 14 and len(set(hand.example_names)) == 14
    assert hand.example_names[0] == "rest"
    assert hand.tracks.shape == (N_FRAMES, 20, 3)
    assert hand.weights.shape == (len(hand.rest_vertices), len(hand.bone_names)) == (len(hand.rest_vertices), 16)


def test_files_have_documented_keys_dtypes_and_shapes(hand, out_dir):
    assert {p.name for p in out_dir.iterdir()} == FILES  # no temporary files left behind
    v, t = len(hand.rest_vertices), len(hand.faces)
    vh, th = len(hand.rest_vertices_high), len(hand.faces_high)
    expect = {
        "examples.npz": {"vertices": (np.float32, (14, v, 3)), "faces": (np.int32, (t, 3)),
                         "controls": (np.int32, (20,)), "labels": ("U", (20,)), "names": ("U", (14,))},
        "details.npz": {"vertices": (np.float32, (14, vh, 3)), "faces": (np.int32, (th, 3))},
        "track.npz": {"tracks": (np.float64, (N_FRAMES, 20, 3)), "visible": (np.bool_, (N_FRAMES, 20)),
                      "fps": (np.float64, ()), "labels": ("U", (20,))},
        "truth.npz": {"vertices": (np.float32, (N_FRAMES, v, 3)), "vertices_high": (np.float32, (N_FRAMES, vh, 3)),
                      "faces": (np.int32, (t, 3)), "faces_high": (np.int32, (th, 3))},
    }
    for name, keys in expect.items():
        with np.load(out_dir / name, allow_pickle=False) as npz:
            assert set(npz.files) == set(keys), name
            for key, (dtype, shape) in keys.items():
                a = npz[key]
                assert a.shape == shape, (name, key)
                assert (a.dtype.kind == "U") if dtype == "U" else (a.dtype == dtype), (name, key, a.dtype)
    with np.load(out_dir / "examples.npz") as npz:
        assert np.array_equal(npz["vertices"], hand.example_vertices)
        assert tuple(npz["labels"]) == LABELS and tuple(npz["names"]) == hand.example_names
    with np.load(out_dir / "track.npz") as npz:
        assert np.array_equal(npz["tracks"], hand.tracks) and float(npz["fps"]) == 30.0
    with np.load(out_dir / "truth.npz") as npz:
        assert np.array_equal(npz["vertices_high"], hand.track_vertices_high)
    assert json.loads((out_dir / "skeleton.json").read_text()) == hand.skeleton
    readme = (out_dir / "README.txt").read_text()
    assert "seed=0" in readme and f"V={v}" in readme and f"Vh={vh}" in readme


def test_files_load_with_the_package_readers(hand, out_dir):
    examples = load_examples(out_dir / "examples.npz")
    assert examples.n_frames == 14 and examples.n_vertices == len(hand.rest_vertices)
    assert list(examples.controls) == list(hand.controls) and tuple(examples.labels) == LABELS
    track = load_track(out_dir / "track.npz")
    assert track.positions.shape == (N_FRAMES, 20, 3) and track.fps == 30.0 and track.visible.all()


def test_a_failed_write_leaves_no_partial_file(hand, tmp_path, monkeypatch):
    def fail(*args, **kwargs):
        raise RuntimeError("simulated crash")

    monkeypatch.setattr(hand_module.json, "dumps", fail)
    with pytest.raises(RuntimeError):
        hand.write(tmp_path / "out")
    # The files before the crash are complete; the one being written never appears.
    assert {p.name for p in (tmp_path / "out").iterdir()} == {"examples.npz", "details.npz"}
    with np.load(tmp_path / "out" / "details.npz") as npz:
        assert np.array_equal(npz["vertices"], hand.example_vertices_high)


@pytest.mark.parametrize("which", ["low", "high"])
def test_meshes_are_closed_oriented_genus_zero(hand, which):
    vertices = hand.rest_vertices if which == "low" else hand.rest_vertices_high
    faces = (hand.faces if which == "low" else hand.faces_high).astype(np.int64)
    directed = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    # Consistent orientation: every directed edge once, and its reverse present.
    assert len(np.unique(directed, axis=0)) == len(directed)
    assert len(np.unique(np.vstack([directed, directed[:, ::-1]]), axis=0)) == len(directed)
    edges = np.unique(np.sort(directed, axis=1), axis=0)
    assert 2 * len(edges) == len(directed)  # every edge in exactly two faces
    assert len(vertices) - len(edges) + len(faces) == 2  # one closed sphere-like surface
    assert np.array_equal(np.unique(faces), np.arange(len(vertices)))
    tri = vertices[faces]
    volume = np.sum(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2]))) / 6
    assert 3e-4 < volume < 5e-4  # outward normals, and a hand's volume in cubic metres


def test_no_degenerate_triangles(hand):
    low = _min_angle_deg(hand.rest_vertices, hand.faces)
    assert low > MIN_ANGLE_DEG and low == pytest.approx(hand.min_angle_deg)
    assert _min_angle_deg(hand.rest_vertices_high, hand.faces_high) > MIN_ANGLE_DEG


def test_proportions(hand):
    lo, hi = hand.rest_vertices.min(axis=0), hand.rest_vertices.max(axis=0)
    tip = hand.rest_vertices[hand.controls[LABELS.index("middle_tip")], 1]
    assert tip == pytest.approx(0.19, abs=0.01)  # wrist crease (y = 0) to middle fingertip
    assert 0.02 < hi[2] - lo[2] < 0.08 and 0.12 < hi[0] - lo[0] < 0.2


def test_high_res_is_loop_subdivision_of_the_rest(hand):
    v, t = len(hand.rest_vertices), len(hand.faces)
    e = len(np.unique(np.sort(hand.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1), axis=0))
    assert len(hand.rest_vertices_high) == v + e and len(hand.faces_high) == 4 * t
    vertices, faces = loop_subdivide(hand.rest_vertices, hand.faces, 1)
    assert np.array_equal(vertices, hand.rest_vertices_high) and np.array_equal(faces, hand.faces_high)


def test_controls(hand):
    assert hand.labels == LABELS and hand.controls.dtype == np.int32
    assert len(set(hand.controls.tolist())) == 20
    normals = _vertex_normals(hand.rest_vertices, hand.faces.astype(np.int64))
    rest = hand.rest_vertices[hand.controls]
    assert normals[hand.controls[0], 2] < -0.7  # the palm centre is on the palmar side
    for c, label in enumerate(LABELS):
        if label.endswith(("_mcp", "_pip", "_dip")) and not label.startswith("thumb"):
            assert normals[hand.controls[c], 2] > 0.5, label  # on the back of the finger
    for finger in ("thumb", "index", "middle", "ring", "pinky"):
        chain = [LABELS.index(label) for label in LABELS if label.startswith(finger)]
        # Base to tip: further from the palm centre at every step.
        dist = np.linalg.norm(rest[chain] - rest[0], axis=1)
        assert np.all(np.diff(dist) > 0.005), finger


def test_skeleton(hand):
    sk = hand.skeleton
    assert sk["format"] == "sparsedeform-skeleton" and sk["version"] == 1 and tuple(sk["labels"]) == LABELS
    joints = sk["joints"]
    assert all(set(j) == {"name", "control", "parent", "type"} and j["type"] == "ball" for j in joints)
    roots = [i for i, j in enumerate(joints) if j["parent"] is None]
    assert [joints[i]["name"] for i in roots] == ["palm_root", "thumb_root"]
    assert all(joints[i]["control"] == 0 for i in roots)
    assert sorted(j["control"] for j in joints if j["parent"] is not None) == list(range(1, 20))
    for i, j in enumerate(joints):
        seen = {i}
        while j["parent"] is not None:  # every chain climbs to a root without a cycle
            assert 0 <= j["parent"] < len(joints) and j["parent"] not in seen
            seen.add(j["parent"])
            j = joints[j["parent"]]
    by_name = {j["name"]: j for j in joints}
    assert joints[by_name["thumb_mcp"]["parent"]]["name"] == "thumb_root"
    for finger in ("index", "middle", "ring", "pinky"):
        assert joints[by_name[f"{finger}_mcp"]["parent"]]["name"] == "palm_root"
        assert joints[by_name[f"{finger}_tip"]["parent"]]["name"] == f"{finger}_dip"
    assert sorted(sk["end_effectors"]) == sorted([0] + [LABELS.index(f"{f}_tip") for f in
                                                        ("thumb", "index", "middle", "ring", "pinky")])


def test_bones_and_weights(hand):
    for transforms in (hand.example_bone_transforms, hand.track_bone_transforms):
        rot = transforms[..., :3, :3]
        assert np.allclose(rot @ np.swapaxes(rot, -1, -2), np.eye(3), atol=1e-12)
        assert np.allclose(np.linalg.det(rot), 1.0)
        assert np.allclose(transforms[..., 3, :], [0, 0, 0, 1])
        assert np.allclose(transforms[:, 0], np.eye(4))  # the palm (root) never moves
    assert np.allclose(hand.example_bone_transforms[0], np.eye(4))
    assert np.allclose(hand.example_vertices[0], hand.rest_vertices, atol=1e-6)
    parents = hand.bone_parents
    assert parents[0] == -1 and all(0 <= parents[b] < b for b in range(1, len(parents)))
    for w in (hand.weights, hand.weights_high):
        assert w.min() >= 0.0 and np.allclose(w.sum(axis=1), 1.0)
    lo, hi = hand.dof_limits.T
    assert np.all((hand.track_angles >= lo - 1e-12) & (hand.track_angles <= hi + 1e-12))


def test_track_is_novel_and_matches_the_truth(hand):
    assert np.allclose(hand.tracks, hand.track_vertices[:, hand.controls], atol=1e-6)
    assert hand.visible.all() and hand.fps == 30.0
    examples = hand.example_vertices.astype(np.float64)
    for frame in hand.track_vertices.astype(np.float64):
        far = np.linalg.norm(examples - frame, axis=2).max(axis=1)
        assert far.min() > 0.002  # some vertex at least 2 mm away from every example pose


def test_high_res_follows_the_low_res_plus_fine_detail(hand):
    for p in range(len(hand.example_names)):
        smooth = loop_subdivide(hand.example_vertices[p].astype(np.float64), hand.faces, 1)[0]
        gap = np.linalg.norm(smooth - hand.example_vertices_high[p], axis=1)
        assert np.sqrt(np.mean(gap ** 2)) < 0.0005, hand.example_names[p]
    assert np.abs(hand.example_detail_depth).max() < 0.0015  # sub-millimetre to about 1 mm


def test_creases_deepen_with_flexion_and_knuckle_wrinkles_flatten(hand):
    w = hand.weights_high
    proximal, middle = hand.bone_names.index("index_proximal"), hand.bone_names.index("index_middle")
    pip_zone = (w[:, proximal] > 0.15) & (w[:, middle] > 0.15)  # skin round the index PIP joint
    z = hand.rest_vertices_high[:, 2]
    centre = z[pip_zone].mean()
    palmar, dorsal = pip_zone & (z < centre - 0.004), pip_zone & (z > centre + 0.004)
    assert palmar.sum() > 10 and dorsal.sum() > 10
    depth = dict(zip(hand.example_names, hand.example_detail_depth))
    assert depth["fist"][palmar].mean() > 2.0 * depth["rest"][palmar].mean() > 0.0
    assert depth["index_curl"][palmar].mean() > depth["half_curl"][palmar].mean() > depth["rest"][palmar].mean()
    assert depth["rest"][dorsal].mean() > 5.0 * max(depth["fist"][dorsal].mean(), 1e-6)


def test_poses_are_not_linear_blend_skinning(hand):
    assert lbs_fit_error(hand) > LBS_MARGIN
    # Sanity of the fit itself: true LBS poses (4 bones per vertex) are fitted exactly.
    top = np.argsort(-hand.weights, axis=1)[:, :4]
    weights = np.take_along_axis(hand.weights, top, axis=1)
    weights /= weights.sum(axis=1, keepdims=True)
    t = hand.example_bone_transforms[:, top]  # (P, V, 4, 4, 4)
    moved = np.einsum("pvcij,vj->pvci", t[..., :3, :3], hand.rest_vertices) + t[..., :3, 3]
    lbs = np.einsum("pvci,vc->pvi", moved, weights)
    assert lbs_fit_error(dataclasses.replace(hand, example_vertices=lbs)) < 1e-9


@pytest.mark.parametrize("kwargs", [
    {"seed": -1}, {"seed": 1.5}, {"seed": True}, {"seed": "0"},
    {"resolution": "huge"}, {"resolution": None},
    {"n_track_frames": 1}, {"n_track_frames": 2.5}, {"n_track_frames": False},
    {"subdivisions": 0}, {"subdivisions": 3}, {"subdivisions": 1.0},
])
def test_bad_arguments_raise_input_error(kwargs):
    with pytest.raises(InputError):
        generate_hand(None, **kwargs)


def test_out_dir_must_be_a_directory(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(InputError):
        generate_hand(blocker, resolution="small", n_track_frames=2)
    with pytest.raises(InputError):
        generate_hand(42, resolution="small", n_track_frames=2)
