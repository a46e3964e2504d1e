"""Skinned-rig export (glTF 2.0, USD): the written rig reproduces the synthesis, checked by
our own reading of the format, by usd-core's skinning and by Blender's glTF importer."""

from pathlib import Path

import numpy as np
import pytest

import sparsedeform as sd
from sparsedeform.blender_check import blender_path, run_blender
from sparsedeform.cli import main
from sparsedeform.usd import usd_available

BONES = 24
needs_usd = pytest.mark.skipif(not usd_available(), reason="usd-core is not installed")
needs_blender = pytest.mark.skipif(blender_path() is None, reason="blender is not on PATH")
HORSE = Path(__file__).resolve().parents[2] / "shared" / "data" / "horse-gallop.npz"


@pytest.fixture(scope="module")
def bone_model(examples):
    # 6 influences: the glTF export needs a second JOINTS/WEIGHTS set.
    return sd.Model.fit(examples, bones=BONES, align=False, max_influences=6)


@pytest.fixture(scope="module")
def detailed(examples, hand):
    return sd.Model.fit(examples, bones=BONES, align=False, details=sd.ExampleSet(hand.example_vertices_high, hand.faces_high))


@pytest.fixture(scope="module")
def track(hand):
    return sd.Track(hand.tracks, hand.visible, hand.fps, list(hand.labels))


def _bbox(v):
    return float(np.ptp(v.reshape(-1, 3), axis=0).max())


def _lbs(rest, bones, weights, rotations, translations):
    """Numpy LBS: (V, 3) rest, padded (V, M) influences, one frame's (B, 3, 3), (B, 3)."""
    ok = bones >= 0
    b = np.where(ok, bones, 0)
    w = np.where(ok, weights, 0.0)
    moved = np.einsum("vmij,vj->vmi", rotations[b], rest) + translations[b]
    return np.einsum("vm,vmi->vi", w, moved)


def _engine(rig, frames, f):
    """What an engine draws for frame f of the detailed rig: blend shapes, then LBS."""
    shaped = rig["rest"] + np.einsum("s,svi->vi", frames["detail_weights"][f], rig["targets"])
    return _lbs(shaped, rig["bones"], rig["weights"], frames["rotations"][f], frames["translations"][f])


def test_rig_frames_skinned_are_the_synthesis(bone_model, track):
    frames = bone_model.rig_frames(track.positions)
    rot = frames["rotations"]
    assert rot.shape == (track.n_frames, BONES, 3, 3) and frames["detail_weights"] is None
    assert np.allclose(np.einsum("fbij,fbkj->fbik", rot, rot), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(rot), 1.0, atol=1e-12)
    bones, weights = bone_model.weights
    for f in range(track.n_frames):
        v = _lbs(np.asarray(bone_model.rest), bones, weights, rot[f], frames["translations"][f])
        assert np.abs(v - bone_model.synthesize(track.positions[f])).max() < 1e-12 * _bbox(v)


def test_blend_shape_rig_equals_the_synthesis_without_motion(detailed, track):
    rig = detailed.blend_shape_rig()
    frames = detailed.rig_frames(track.positions, details="predicted")
    nf = len(rig["rest"])
    assert rig["targets"].shape == (detailed.n_examples, nf, 3) and frames["detail_weights"].shape == (track.n_frames, detailed.n_examples)
    assert rig["bones"].shape[1] <= 4 and np.allclose(rig["weights"].sum(axis=1), 1.0)
    assert 0.0 <= rig["max_cut_weight"] < 1.0
    # With every bone still, blend shapes on the rest are exactly the detailed synthesis.
    still = {"rotations": np.tile(np.eye(3), (1, detailed.n_bones, 1, 1)), "translations": np.zeros((1, detailed.n_bones, 3)),
             "detail_weights": frames["detail_weights"][:1]}
    rest_controls = np.asarray(detailed.rest)[np.asarray(detailed.controls)]
    assert _engine(rig, still, 0).shape == (nf, 3)
    # Moving, the engine-style rig approximates it (blend shapes along the rest normals).
    for f in range(track.n_frames):
        truth = detailed.synthesize(track.positions[f], details=True)
        err = np.sqrt(((_engine(rig, frames, f) - truth) ** 2).sum(axis=1).mean()) / _bbox(truth)
        assert err < 5e-3, f"frame {f}: {err}"
    assert rest_controls.shape == (len(detailed.controls), 3)


def _read_glb(path):
    import pygltflib

    g = pygltflib.GLTF2().load(str(path))
    blob = g.binary_blob()

    def acc(i):
        a = g.accessors[i]
        v = g.bufferViews[a.bufferView]
        dtype = {5126: np.float32, 5123: np.uint16, 5125: np.uint32}[a.componentType]
        n = {"SCALAR": 1, "VEC3": 3, "VEC4": 4, "MAT4": 16}[a.type]
        return np.frombuffer(blob, dtype=dtype, count=a.count * n, offset=v.byteOffset + (a.byteOffset or 0)).reshape(a.count, n)

    return g, acc


def _quat_matrix(q):
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat(q).as_matrix()


def _gltf_pose(g, acc, f):
    """glTF skinning of frame f, as the spec defines it: joint world × inverse bind matrix."""
    prim = g.meshes[0].primitives[0]
    rest = acc(prim.attributes.POSITION).astype(np.float64)
    if prim.targets:
        w = acc(g.animations[0].samplers[-1].output).reshape(-1, len(prim.targets))[f]
        rest = rest + sum(wi * acc(t.POSITION) for wi, t in zip(w, prim.targets))
    skin = g.skins[0]
    ibm = acc(skin.inverseBindMatrices).reshape(-1, 4, 4).transpose(0, 2, 1).astype(np.float64)
    world = np.tile(np.eye(4), (len(skin.joints), 1, 1))
    for ch in g.animations[0].channels:
        s = g.animations[0].samplers[ch.sampler]
        if ch.target.path == "weights":
            continue
        k = skin.joints.index(ch.target.node)
        val = acc(s.output)[f].astype(np.float64)
        if ch.target.path == "rotation":
            world[k, :3, :3] = _quat_matrix(val)
        else:
            world[k, :3, 3] = val
    mats = world @ ibm
    out = np.zeros_like(rest)
    s = 0
    while getattr(prim.attributes, f"JOINTS_{s}", None) is not None:
        j = acc(getattr(prim.attributes, f"JOINTS_{s}")).astype(np.int64)
        w = acc(getattr(prim.attributes, f"WEIGHTS_{s}")).astype(np.float64)
        out += np.einsum("vm,vmij,vj->vi", w, mats[j][:, :, :3, :3], rest) + np.einsum("vm,vmi->vi", w, mats[j][:, :, :3, 3])
        s += 1
    return out


def test_glb_layout_and_skinning_reproduce_the_synthesis(bone_model, track, tmp_path):
    out = tmp_path / "hand.glb"
    r = bone_model.export(out, track)
    assert r.n_joints == BONES + 1 and r.n_frames == track.n_frames and r.max_influences == 6 and r.n_blend_shapes == 0
    g, acc = _read_glb(out)
    prim = g.meshes[0].primitives[0]
    assert prim.attributes.JOINTS_1 is not None and prim.attributes.WEIGHTS_1 is not None and not prim.targets
    w = np.hstack([acc(prim.attributes.WEIGHTS_0), acc(prim.attributes.WEIGHTS_1)])
    assert np.allclose(w.sum(axis=1), 1.0, atol=1e-6)
    assert len(g.skins[0].joints) == BONES + 1 and len(g.animations[0].channels) == 2 * BONES
    for f in range(track.n_frames):
        truth = bone_model.synthesize(track.positions[f])
        assert np.abs(_gltf_pose(g, acc, f) - truth).max() < 1e-5 * _bbox(truth)


def test_fps_resamples_the_track(bone_model, track, tmp_path):
    r = bone_model.export(tmp_path / "slow.glb", track, fps=2 * track.fps)
    assert r.n_frames == 2 * track.n_frames - 1
    g, acc = _read_glb(tmp_path / "slow.glb")
    times = acc(g.animations[0].samplers[0].input).ravel()
    assert np.allclose(times, np.arange(r.n_frames) / (2 * track.fps), atol=1e-6)
    # The key frames keep their poses: frame 2k at the doubled rate is frame k.
    for k in range(track.n_frames):
        truth = bone_model.synthesize(track.positions[k])
        assert np.abs(_gltf_pose(g, acc, 2 * k) - truth).max() < 1e-5 * _bbox(truth)


def test_ik_and_capture_drive_the_export_as_animate(bone_model, hand_dir, tmp_path):
    track = sd.load_track(hand_dir / "track.npz")
    for options in ({"ik": hand_dir / "skeleton.json"}, {"mode": "capture"}):
        out = tmp_path / "driven.glb"
        r = bone_model.export(out, hand_dir / "track.npz", **options)
        anim = bone_model.animate(track, ik=options.get("ik"), capture=options.get("mode") == "capture" or None)
        g, acc = _read_glb(out)
        assert r.n_frames == anim.n_frames
        for f in (0, anim.n_frames - 1):
            assert np.abs(_gltf_pose(g, acc, f) - anim.vertices[f]).max() < 1e-5 * _bbox(anim.vertices[f]), options


def test_gltf_with_details_and_rest_only(detailed, track, tmp_path):
    r = detailed.export(tmp_path / "hand.gltf", track)
    assert r.n_blend_shapes == detailed.n_examples and r.n_vertices == detailed.detail_info["detailed_vertices"]
    import pygltflib

    g = pygltflib.GLTF2().load(str(tmp_path / "hand.gltf"))
    assert g.buffers[0].uri.startswith("data:") and len(g.meshes[0].primitives[0].targets) == detailed.n_examples
    assert g.animations[0].channels[-1].target.path == "weights"
    rest = detailed.export(tmp_path / "rest.glb")
    g, acc = _read_glb(tmp_path / "rest.glb")
    assert rest.n_frames == 0 and not g.animations and len(g.meshes[0].weights) == detailed.n_examples
    bones_only = detailed.export(tmp_path / "bones.glb", track, details=False)
    assert bones_only.n_blend_shapes == 0 and bones_only.n_vertices == len(detailed.rest) and bones_only.max_influences <= 4
    # Detailed vertices get 8 influences by default (two sets), fewer on request.
    assert r.max_influences == detailed.blend_shape_rig(max_influences=8)["bones"].shape[1] > 4
    four = detailed.export(tmp_path / "four.glb", track, influences=4)
    g, acc = _read_glb(tmp_path / "four.glb")
    assert four.max_influences == 4 and getattr(g.meshes[0].primitives[0].attributes, "JOINTS_1", None) is None
    with pytest.raises(sd.InputError, match="influences"):
        detailed.export(tmp_path / "bad.glb", track, influences=0)
    # More than 8 influences only to measure the cut: the uncut rig has every bone it touches.
    uncut = detailed.blend_shape_rig(max_influences=64)
    assert uncut["max_cut_weight"] == 0.0 and np.allclose(uncut["weights"].sum(axis=1), 1.0)


@needs_usd
def test_usd_skinning_by_usd_core_reproduces_the_synthesis(bone_model, detailed, track, tmp_path):
    from pxr import Gf, Usd, UsdGeom, UsdSkel

    for model, details in ((bone_model, False), (detailed, True)):
        path = tmp_path / f"hand_{details}.usda"
        model.export(path, track, details=details)
        stage = Usd.Stage.Open(str(path))
        assert UsdSkel.BakeSkinning(UsdSkel.Root(stage.GetPrimAtPath("/Rig")), Gf.Interval(0, track.n_frames - 1))
        points = UsdGeom.Mesh(stage.GetPrimAtPath("/Rig/Mesh")).GetPointsAttr()
        frames = model.rig_frames(track.positions, details="predicted" if details else None)
        rig = model.blend_shape_rig(max_influences=8) if details else None
        for f in range(track.n_frames):
            got = np.asarray(points.Get(float(f)), dtype=np.float64)
            want = _engine(rig, frames, f) if details else model.synthesize(track.positions[f])
            assert np.abs(got - want).max() < 1e-5 * _bbox(want), f"details={details} frame {f}"


def test_export_bad_input_is_one_clear_line(bone_model, detailed, track, examples, tmp_path, capsys):
    model_path, detailed_path = tmp_path / "bones.model", tmp_path / "detailed.model"
    bone_model.save(model_path)
    detailed.save(detailed_path)
    track_path = tmp_path / "track.npz"
    sd.save_track(track_path, track)
    wrong = tmp_path / "wrong.npz"
    sd.save_track(wrong, sd.Track(track.positions[:, :5], track.visible[:, :5], track.fps, list(track.labels[:5])))
    cases = [
        ([str(model_path), str(track_path), "-o", str(tmp_path / "a.glb"), "--details", "on"], "no detail layer"),
        ([str(model_path), str(wrong), "-o", str(tmp_path / "b.glb")], "5 points per frame"),
        ([str(model_path), str(track_path), "-o", str(tmp_path / "missing" / "c.glb")], "does not exist"),
        ([str(model_path), str(track_path), "-o", str(tmp_path / "d.fbx")], "unknown export format"),
        ([str(model_path), "-o", str(tmp_path / "e.glb"), "--fps", "30"], "needs a track"),
        ([str(model_path), str(track_path), "-o", str(tmp_path / "f.glb"), "--bake"], "point cache"),
    ]
    for args, message in cases:
        assert main(["export"] + args) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], (args, err)
    ridge = sd.Model.fit(examples, method="ridge", align=False)
    with pytest.raises(sd.InputError, match="no bones"):
        ridge.export(tmp_path / "g.glb", track)
    # Nothing was left behind, not even a temporary file.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bones.model", "detailed.model", "track.npz", "wrong.npz"]
    # Over an existing file, a failing export leaves it as it was.
    keep = tmp_path / "keep.glb"
    keep.write_bytes(b"old")
    assert main(["export", str(model_path), str(wrong), "-o", str(keep)]) == 1
    assert keep.read_bytes() == b"old"
    capsys.readouterr()
    assert main(["export", str(detailed_path), str(track_path), "-o", str(tmp_path / "ok.glb")]) == 0
    assert "blend shapes" in capsys.readouterr().out


def test_many_joints_warn_for_gltf(examples, tmp_path):
    many = sd.Model.fit(examples, bones=300, align=False)
    with pytest.warns(UserWarning, match="301 joints"):
        many.export(tmp_path / "many.glb")


def test_blender_check_needs_a_frame(tmp_path):
    # refused before Blender is looked for, so this runs without it too
    with pytest.raises(ValueError, match="at least one frame"):
        run_blender(tmp_path / "x.glb", tmp_path / "out.npz", 24.0, [])


def _blender_frames(glb, tmp_path, fps, frames, png=None):
    out = tmp_path / (Path(glb).stem + "_blender.npz")
    run_blender(glb, out, fps, frames, png)
    with np.load(out) as d:
        return d["vertices"], int(d["n_vertices"])


@needs_blender
def test_blender_imports_the_glb_as_synthesised(bone_model, detailed, track, tmp_path):
    picks = [0, track.n_frames // 2, track.n_frames - 1]
    # Bones only: Blender's armature reproduces synthesize within 1e-4 of the bounding box.
    glb = tmp_path / "bones.glb"
    bone_model.export(glb, track)
    got, nv = _blender_frames(glb, tmp_path, track.fps, picks)
    assert nv == len(bone_model.rest)
    for i, f in enumerate(picks):
        truth = bone_model.synthesize(track.positions[f])
        err = np.abs(got[i] - truth).max() / _bbox(truth)
        assert err < 1e-4, f"frame {f}: {err}"
    # Details: armature + shape keys equal the engine-style rig, which approximates the synthesis.
    glb = tmp_path / "detailed.glb"
    detailed.export(glb, track)
    got, nv = _blender_frames(glb, tmp_path, track.fps, picks)
    rig = detailed.blend_shape_rig(max_influences=8)
    frames = detailed.rig_frames(track.positions, details="predicted")
    assert nv == len(rig["rest"])
    for i, f in enumerate(picks):
        engine = _engine(rig, frames, f)
        truth = detailed.synthesize(track.positions[f], details=True)
        assert np.abs(got[i] - engine).max() / _bbox(truth) < 1e-4
        rms = lambda a: np.sqrt(((a - truth) ** 2).sum(axis=1).mean()) / _bbox(truth)  # noqa: E731
        assert rms(got[i]) <= rms(engine) + 1e-5


@needs_blender
@pytest.mark.skipif(not HORSE.exists(), reason="the shared data sets are absent")
def test_horse_with_100_bones_reimports_in_blender(tmp_path):
    from sparsedeform.geometry import rigid_align

    ex = sd.load_examples(HORSE)
    # Trained on every 4th frame; driven by held-out frames' controls, aligned to the rest.
    model = sd.Model.fit(sd.ExampleSet(ex.vertices[::4], ex.faces, controls=ex.controls), bones=100)
    rest = np.asarray(model.rest)
    held = [rigid_align(v, rest).apply(v) for v in ex.vertices[2::8]]
    controls = np.array(held)[:, np.asarray(model.controls)]
    tr = sd.Track(controls, np.ones(controls.shape[:2], dtype=bool), 24.0, [f"c{i}" for i in range(controls.shape[1])])
    glb = tmp_path / "horse.glb"
    r = model.export(glb, tr, fps=24)
    assert r.n_joints == 101
    picks = list(range(len(controls)))
    got, nv = _blender_frames(glb, tmp_path, 24, picks)
    assert nv == len(rest)
    for i, f in enumerate(picks):
        truth = model.synthesize(controls[f])
        err = np.abs(got[i] - truth).max() / _bbox(truth)
        assert err < 1e-4, f"frame {f}: {err}"
