"""The fine-scale layer on the command line: train/synth/crossval/bench detail options, the
renderer, bad input (unknown mode, wrong vertex counts, NaN) and the shared data sets."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import sparsedeform as sd
from sparsedeform.model import Model

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
BONES = 60


def run(*args, cwd=None):
    p = subprocess.run([sys.executable, "-m", "sparsedeform.cli", *map(str, args)], capture_output=True, text=True, cwd=cwd)
    assert "Traceback" not in p.stderr, p.stderr
    return p


@pytest.fixture(scope="module")
def detailed_model(hand_dir, tmp_path_factory):
    path = tmp_path_factory.mktemp("model") / "d.model"
    p = run("train", hand_dir / "examples.npz", "--bones", BONES, "--details", hand_dir / "details.npz", "-o", path)
    assert p.returncode == 0, p.stderr
    assert "11514 detailed vertices" in p.stdout and "44 bytes per detailed vertex" in p.stdout, p.stdout
    info = run("info", path)
    assert info.returncode == 0 and "details (meshes): 1 Loop level(s), 11514 detailed vertices" in info.stdout, info.stdout
    return path


def test_synth_writes_detailed_frames(detailed_model, hand_dir, tmp_path):
    out = tmp_path / "s.npz"
    for extra, nv in (([], 11514), (["--detail-mode", "static"], 11514), (["--no-details"], 2880)):
        p = run("synth", detailed_model, hand_dir / "track.npz", "-o", out, *extra)
        assert p.returncode == 0, p.stderr
        with np.load(out) as z:
            assert z["vertices"].shape == (6, nv, 3)
    model = Model.load(detailed_model)
    track = sd.load_track(hand_dir / "track.npz")
    with np.load(out.with_name("s.npz")) as z:
        np.testing.assert_allclose(z["vertices"], model.synthesize(track.positions), rtol=1e-6, atol=1e-6)
    p = run("synth", detailed_model, hand_dir / "track.npz", "-o", out, "--detail-mode", "bumpy")
    assert p.returncode == 1 and "unknown detail mode 'bumpy'" in p.stderr


def test_crossval_with_details_reports_every_mode(hand_dir, tmp_path):
    pred, rep = tmp_path / "p.npz", tmp_path / "r.json"
    p = run("crossval", hand_dir / "examples.npz", "--bones", BONES, "--details", hand_dir / "details.npz",
            "--train-frames", "0,2,4,6,8,10,12", "--out", pred, "--json", rep)
    assert p.returncode == 0, p.stderr
    r = json.loads(rep.read_text())
    modes = r["details"]["modes"]
    assert set(modes) == {"predicted", "static", "cascaded", "none"}
    assert r["details"]["compared_vertices"] == 11514 and r["detail_mode"] == "predicted"
    assert r["mean_normal_angle"] == pytest.approx(modes["predicted"]["mean_normal_angle"])
    with np.load(pred) as z:
        assert z["vertices"].shape == (7, 11514, 3) and z["faces"].shape[0] == 4 * 5756
        assert list(z["frames"]) == [1, 3, 5, 7, 9, 11, 13]
    assert "normal angle" in p.stdout


def test_bench_with_details(hand_dir, tmp_path):
    out = tmp_path / "b.json"
    p = run("bench", hand_dir / "examples.npz", "--bones", BONES, "--frames", "3", "--details", "smooth",
            "--subdivisions", "1", "--json", out)
    assert p.returncode == 0, p.stderr
    r = json.loads(out.read_text())
    assert r["detailed_vertices"] == 11514 and r["subdivisions"] == 1 and r["upsample"] == 0
    assert r["bytes_per_detailed_vertex"] == 44
    ms = r["synth_ms"]
    for stage in ("rotations", "translations", "skinning", "subdivide", "normals_displace"):
        assert ms[stage] >= 0
    assert ms["total"] >= ms["subdivide"] + ms["normals_displace"]


@pytest.mark.parametrize("args, message", [
    (["--details", "smooth", "--subdivisions", "3"], "argument --subdivisions: 3 is out of range (must be in 0..2)"),
    (["--details", "smooth", "--smoothing", "-1"], "argument --smoothing: -1 is out of range (must be at least 0)"),
    (["--details", "nowhere.npz"], "no such file"),
])
def test_train_rejects_bad_detail_options(hand_dir, tmp_path, args, message):
    p = run("train", hand_dir / "examples.npz", "--bones", BONES, *args, "-o", tmp_path / "m.model")
    assert p.returncode == (2 if "argument --" in message else 1) and message in p.stderr, p.stderr
    assert not (tmp_path / "m.model").exists()


def test_crossval_rejects_unknown_mode(hand_dir, tmp_path):
    p = run("crossval", hand_dir / "examples.npz", "--details", "smooth", "--detail-mode", "wavy",
            "--out", tmp_path / "p.npz", "--json", tmp_path / "r.json")
    assert p.returncode == 1 and "unknown detail mode 'wavy'" in p.stderr


def test_train_rejects_bad_detail_meshes(hand_dir, tmp_path):
    z = np.load(hand_dir / "details.npz")
    v, f = z["vertices"].astype(np.float64), z["faces"]
    few = tmp_path / "few.npz"
    sd.save_mesh_sequence(few, v[:5], f)
    p = run("train", hand_dir / "examples.npz", "--bones", BONES, "--details", few, "-o", tmp_path / "m.model")
    assert p.returncode == 1 and "5 detail meshes for 14 examples" in p.stderr, p.stderr
    nan = tmp_path / "nan.npz"
    v[2, 9, 0] = np.nan
    np.savez(nan, vertices=v, faces=f)
    p = run("train", hand_dir / "examples.npz", "--bones", BONES, "--details", nan, "-o", tmp_path / "m.model")
    assert p.returncode == 1 and "non-finite" in p.stderr, p.stderr


def test_crossval_needs_matching_truth_topology(hand_dir, tmp_path):
    # Details of one level, a detailed mesh of two: nothing to compare vertex by vertex.
    p = run("crossval", hand_dir / "examples.npz", "--bones", BONES, "--details", hand_dir / "details.npz",
            "--subdivisions", "2", "--train-frames", "0,3,6,9,12", "--out", tmp_path / "p.npz",
            "--json", tmp_path / "r.json")
    assert p.returncode == 1 and "topology" in p.stderr, p.stderr


def test_render_is_deterministic(tmp_path):
    import trimesh

    from sparsedeform.render import render, view_rotation, write_png

    m = trimesh.creation.icosphere(subdivisions=3)
    img = render(m.vertices, m.faces, camera_from_world=view_rotation(20, 10), centre=[0, 0, 0], half_size=1.1,
                 width=64, height=48)
    assert img.shape == (48, 64, 3) and img.dtype == np.uint8
    assert (img[24, 32] < 250).any() and (img[0, 0] == 255).all()  # sphere in the middle, background at the corner
    a, b = tmp_path / "a.png", tmp_path / "b.png"
    write_png(a, img)
    write_png(b, render(m.vertices, m.faces, camera_from_world=view_rotation(20, 10), centre=[0, 0, 0],
                        half_size=1.1, width=64, height=48))
    assert a.read_bytes() == b.read_bytes() and a.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.skipif(not (SHARED / "samba.npz").exists(), reason="needs ../shared/data")
def test_samba_predicted_details_beat_static_and_none():
    """Samba's 15 training frames, 5 held-out frames: predicted details beat the static map and
    no details on the local (detail) normal angle, and no details on the plain angle."""
    from sparsedeform.detail_evaluation import crossval_details

    ex = sd.load_examples(SHARED / "samba.npz")
    train = [0, 12, 25, 37, 50, 62, 75, 87, 99, 112, 124, 137, 149, 162, 174]
    frames = train + [6, 30, 56, 90, 120]
    sub = sd.ExampleSet(ex.vertices[frames], ex.faces, controls=ex.controls)
    r = crossval_details(sub, details="smooth", subdivisions=0, train_frames=list(range(len(train))))
    local = {m: float(np.mean(e["local_normal_angle"])) for m, e in r.modes.items()}
    plain = {m: float(np.mean(e["normal_angle"])) for m, e in r.modes.items()}
    assert local["predicted"] < local["static"] and local["predicted"] < local["none"], local
    assert plain["predicted"] < plain["none"], plain


def test_oracle_bounds_what_detail_models_can_gain(hand_dir):
    """The truth's own displacements on the predicted base beat every detail mode on the local
    angle and no details on the plain angle; it is absent when the truth lacks the detailed
    topology (``smooth`` with a Loop level)."""
    from sparsedeform.detail_evaluation import crossval_details

    ex = sd.load_examples(hand_dir / "examples.npz")
    train = [0, 2, 4, 6, 8, 10, 12]
    r = crossval_details(ex, details=hand_dir / "details.npz", bones=BONES, train_frames=train)
    assert r.oracle is not None and len(r.oracle["normal_angle"]) == 7
    local = {m: float(np.mean(e["local_normal_angle"])) for m, e in r.modes.items()}
    oracle_local = float(np.mean(r.oracle["local_normal_angle"]))
    assert oracle_local < min(local.values()), (oracle_local, local)
    assert float(np.mean(r.oracle["normal_angle"])) < float(np.mean(r.modes["none"]["normal_angle"]))
    assert r.report()["details"]["oracle"]["mean_local_normal_angle"] == pytest.approx(oracle_local)
    r1 = crossval_details(ex, details="smooth", subdivisions=1, bones=BONES, train_frames=train)
    assert r1.oracle is None and r1.report()["details"]["oracle"] is None
