"""The command line: real processes, exit codes, messages, no tracebacks, no partial files."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import sparsedeform as sd

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


def run(*args, cwd=None):
    p = subprocess.run([sys.executable, "-m", "sparsedeform.cli", *map(str, args)],
                       capture_output=True, text=True, cwd=cwd)
    assert "Traceback" not in p.stderr, p.stderr
    return p


@pytest.fixture()
def sphere_set(tmp_path):
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=3)
    v = np.asarray(m.vertices)
    rng = np.random.default_rng(0)
    frames = [v]
    for k in range(3):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        q *= np.sign(np.linalg.det(q))
        frames.append(v @ q.T + rng.normal(size=3))
    path = tmp_path / "spheres.npz"
    sd.save_examples(path, sd.ExampleSet(np.stack(frames), np.asarray(m.faces)))
    return path


def test_info_describes_examples(sphere_set):
    p = run("info", sphere_set)
    assert p.returncode == 0
    assert "4 frames" in p.stdout and "642 vertices" in p.stdout


def test_controls_suggest_writes_a_valid_file(sphere_set, tmp_path):
    out = tmp_path / "controls.txt"
    p = run("controls", "suggest", sphere_set, "-n", "8", "-o", out)
    assert p.returncode == 0, p.stderr
    idx, _ = sd.load_controls(out, 642)
    assert len(idx) == 8 and len(set(idx.tolist())) == 8
    p = run("controls", "suggest", sphere_set, "-n", "8")
    assert [int(x) for x in p.stdout.split()] == idx.tolist()


def test_align_makes_frames_coincide(sphere_set, tmp_path):
    out = tmp_path / "aligned.npz"
    assert run("align", sphere_set, "-o", out).returncode == 0
    ex = sd.load_examples(out)
    assert np.abs(ex.vertices - ex.vertices[0]).max() < 1e-9


@pytest.mark.parametrize(
    "args,match",
    [
        (["info", "missing.npz"], "no such file"),
        (["controls", "suggest", "missing.npz"], "missing.npz"),
        (["info", "notes.xyz"], "unknown file type"),
    ],
)
def test_errors_are_one_line_messages(tmp_path, args, match):
    (tmp_path / "notes.xyz").write_text("hello")
    p = run(*args, cwd=tmp_path)
    assert p.returncode != 0
    assert match in p.stderr
    assert p.stderr.startswith("sparsedeform: error:")


def test_bad_requests_leave_no_output(sphere_set, tmp_path):
    out = tmp_path / "c.txt"
    p = run("controls", "suggest", sphere_set, "-n", "100000", "-o", out)
    assert p.returncode != 0 and "cannot choose" in p.stderr
    p = run("controls", "suggest", sphere_set, "--frame", "9", "-o", out)
    assert p.returncode != 0 and "--frame 9" in p.stderr
    assert list(tmp_path.iterdir()) == [sphere_set]


def test_corrupt_file_is_reported(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"PK\x03\x04 definitely not a zip archive")
    p = run("info", bad)
    assert p.returncode != 0 and "bad.npz" in p.stderr


@pytest.mark.skipif(not SHARED.is_dir(), reason="shared data folder is absent")
def test_info_on_shared_data():
    p = run("info", SHARED / "horse-poses.npz")
    assert p.returncode == 0 and "8431 vertices" in p.stdout


def _write_obj(path, v, f):
    with open(path, "w") as h:
        h.writelines(f"v {x} {y} {z}\n" for x, y, z in v)
        h.writelines(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in f)


TET_V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
TET_F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])


@pytest.mark.parametrize(
    "case,match",
    [
        ("topology", "pose10.obj"),
        ("nan", "non-finite"),
        ("range", "pose1.obj line 5: face refers to vertex 10"),
    ],
)
def test_bad_example_sets_are_rejected_by_every_command(tmp_path, case, match):
    folder = tmp_path / "poses"
    folder.mkdir()
    for i in (1, 2, 10):
        v, f = TET_V.copy(), TET_F.copy()
        if i == 10 and case == "topology":
            f = f[[1, 0, 2, 3]]
        if i == 2 and case == "nan":
            v[1, 1] = np.nan
        if i == 1 and case == "range":
            f = f.copy()
            f[0, 0] = 9
        _write_obj(folder / f"pose{i}.obj", v, f)
    out = tmp_path / "out.npz"
    for args in (["info", folder], ["align", folder, "-o", out], ["controls", "suggest", folder, "-n", "2", "-o", out]):
        p = run(*args)
        assert p.returncode == 1, (args, p.stdout)
        assert match in p.stderr, (args, p.stderr)
    model, report = tmp_path / "m.model", tmp_path / "r.json"
    for args in (["train", folder, "-o", model], ["bench", folder, "--json", report],
                 ["crossval", folder, "--out", out, "--json", report]):
        code, _, err = call(*args)  # in-process: the same code path, less start-up time
        assert code == 1 and match in err, (args, err)
    assert not out.exists() and not model.exists() and not report.exists()
    assert not [x for x in tmp_path.iterdir() if x.name.startswith(".")]  # no temp files left


# ------------------------------------------------------------------ train, synth, crossval, bench, demo
# Round trips run real processes; the error matrix calls main() in-process (same code path,
# a fraction of the start-up time).

import contextlib
import io
import json

from sparsedeform.cli import main
from sparsedeform.model import DEFAULT_METHOD, METHODS, Model

BONES = "60"
REPORT_KEYS = {"method", "frames", "rms", "mean_rms", "bones", "train_seconds", "synth_ms", "options",
               "examples", "vertices", "controls"}


def call(*args):
    """(exit code, stdout, stderr) of the CLI run in this process."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in args])
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def trained(hand_dir, tmp_path_factory):
    path = tmp_path_factory.mktemp("model") / "hand.model"
    p = run("train", hand_dir / "examples.npz", "--bones", BONES, "-o", path)
    assert p.returncode == 0, p.stderr
    assert "2880 vertices" in p.stdout and "60 bones" in p.stdout and "LBS fitting error" in p.stdout
    return path


def _only(folder):
    return sorted(p.name for p in folder.iterdir())


def test_train_writes_a_model_that_info_describes(trained):
    model = Model.load(trained)
    assert model.method == DEFAULT_METHOD and model.n_bones == 60 and model.n_examples == 14
    p = run("info", trained)
    assert p.returncode == 0, p.stderr
    for word in (f"method {DEFAULT_METHOD}", "2880 vertices", "5756 triangles", "20 controls", "60 bones",
                 "14 examples", "kc=7", "beta=3"):
        assert word in p.stdout, p.stdout


def test_synth_npz_is_the_model_applied_to_the_track(trained, hand_dir, tmp_path):
    out = tmp_path / "synth.npz"
    p = run("synth", trained, hand_dir / "track.npz", "-o", out)
    assert p.returncode == 0, p.stderr
    with np.load(out) as z:
        v, f = z["vertices"], z["faces"]
    track = sd.load_track(hand_dir / "track.npz")
    model = Model.load(trained)
    assert v.shape == (6, 2880, 3) and np.array_equal(f, model.faces)
    assert np.array_equal(v, model.synthesize(track.positions))
    with np.load(hand_dir / "truth.npz") as z:  # and it is the hand, near its true poses
        truth = z["vertices"]
    assert max(sd.rms_error(a, b, model.rest) for a, b in zip(v, truth)) < 0.1
    assert _only(tmp_path) == ["synth.npz"]


def test_synth_obj_writes_one_file_per_frame(trained, hand_dir, tmp_path):
    p = run("synth", trained, hand_dir / "track.npz", "-o", tmp_path / "pose.obj")
    assert p.returncode == 0, p.stderr
    assert _only(tmp_path) == [f"pose_{i:04d}.obj" for i in range(6)]
    model = Model.load(trained)
    track = sd.load_track(hand_dir / "track.npz")
    v, f = sd.load_mesh(tmp_path / "pose_0003.obj")
    assert np.array_equal(v, model.synthesize(track.positions[3])) and np.array_equal(f, model.faces)
    # one frame: exactly the named file
    one = sd.Track(track.positions[:1], track.visible[:1], track.fps)
    sd.save_track(tmp_path / "one.npz", one)
    assert call("synth", trained, tmp_path / "one.npz", "-o", tmp_path / "one.ply")[0] == 0
    assert (tmp_path / "one.ply").is_file() and not list(tmp_path.glob("one_*"))


def test_synth_rejects_bad_tracks_and_leaves_nothing(trained, hand_dir, tmp_path):
    track = sd.load_track(hand_dir / "track.npz")
    sd.save_track(tmp_path / "k19.npz", sd.Track(track.positions[:, :19], track.visible[:, :19], track.fps))
    hidden = track.visible.copy()
    hidden[[2, 4], 7] = False
    sd.save_track(tmp_path / "gaps.npz", sd.Track(track.positions, hidden, track.fps))
    (tmp_path / "junk.model").write_bytes(trained.read_bytes()[:-100])
    before = _only(tmp_path)
    cases = [
        ([trained, tmp_path / "k19.npz"], "19 points per frame, but the model has 20 control points"),
        ([trained, tmp_path / "gaps.npz"], "missing (not visible) in 2 of 6 frames (2, 4)"),
        ([trained, tmp_path / "gaps.npz"], "animate --mode capture"),
        ([tmp_path / "junk.model", hand_dir / "track.npz"], "junk.model: model file is truncated"),
        ([tmp_path / "none.model", hand_dir / "track.npz"], "none.model: no such model file"),
        ([hand_dir / "track.npz", hand_dir / "track.npz"], "not a sparsedeform model file"),
        ([trained, tmp_path / "none.npz"], "none.npz: no such file"),
    ]
    for args, match in cases:
        for out in ("out.npz", "out.obj"):
            code, _, err = call("synth", *args, "-o", tmp_path / out)
            assert code == 1 and match in err and err.startswith("sparsedeform: error:"), (args, err)
    code, _, err = call("synth", trained, hand_dir / "track.npz", "-o", tmp_path / "out.txt")
    assert code == 1 and "unknown output extension '.txt'" in err
    code, _, err = call("synth", trained, hand_dir / "track.npz", "-o", tmp_path / "no" / "out.npz")
    assert code == 1 and "does not exist" in err
    assert _only(tmp_path) == before


def test_train_rejects_bad_requests_and_leaves_nothing(hand_dir, tmp_path):
    ex = hand_dir / "examples.npz"
    (tmp_path / "c.txt").write_text("0\n5\n99999\n")
    cases = [
        (["--method", "nope"], "unknown method 'nope'; choose one of " + ", ".join(METHODS)),
        (["--controls", tmp_path / "c.txt"], "c.txt line 3: vertex index 99999 is out of range"),
        (["--controls", tmp_path / "none.txt"], "none.txt: no such file"),
    ]
    for extra, match in cases:
        code, _, err = call("train", ex, *extra, "-o", tmp_path / "m.model")
        assert code == 1 and match in err, (extra, err)
    # Numbers out of range are usage errors (2), named by their option, before any work.
    usage = [
        (["--bones", "0"], "argument --bones: 0 is out of range (must be at least 1)"),
        (["--kc", "0"], "argument --kc: 0 is out of range (must be at least 1)"),
        (["--kp", "x"], "argument --kp: 'x' is not an integer"),
        (["--max-influences", "9"], "argument --max-influences: 9 is out of range (must be in 1..8)"),
        (["--beta", "-1"], "argument --beta: -1 is out of range (must be finite, > 0)"),
        (["--beta", "nan"], "argument --beta: nan is out of range"),
    ]
    for extra, match in usage:
        code, _, err = call("train", ex, *extra, "-o", tmp_path / "m.model")
        assert code == 2 and match in err and err.count("\n") == 1, (extra, err)
    code, _, err = call("train", ex, "-o", tmp_path / "no" / "m.model")
    assert code == 1 and "folder" in err and "does not exist" in err
    code, _, err = call("train", tmp_path / "none.npz", "-o", tmp_path / "m.model")
    assert code == 1 and "none.npz" in err
    assert _only(tmp_path) == ["c.txt"]


@pytest.fixture(scope="module")
def moved_examples(hand_dir, tmp_path_factory):
    """The hand examples with frame 5 turned a quarter turn, so that predictions in the input's
    own frame differ visibly from predictions in the aligned frame."""
    ex = sd.load_examples(hand_dir / "examples.npz")
    v = ex.vertices.copy()
    turn = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    v[5] = v[5] @ turn.T + [0.1, 0.0, 0.0]
    path = tmp_path_factory.mktemp("moved") / "examples.npz"
    sd.save_examples(path, sd.ExampleSet(v, ex.faces, controls=ex.controls))
    return path, v


def test_crossval_leave_one_out(moved_examples, tmp_path):
    path, v = moved_examples
    pred, report = tmp_path / "pred.npz", tmp_path / "report.json"
    p = run("crossval", path, "--bones", BONES, "--out", pred, "--json", report)
    assert p.returncode == 0, p.stderr
    assert "leave-one-out: 14 frames predicted" in p.stdout
    with np.load(pred) as z:
        frames, vertices = z["frames"], z["vertices"]
    assert frames.tolist() == list(range(14)) and vertices.shape == (14, 2880, 3)
    # in the input's own frame: the prediction of the turned frame is turned too
    assert sd.rms_error(vertices[5], v[5], v[0]) < 0.1
    assert sd.rms_error(vertices[5], v[6], v[0]) > 0.2
    r = json.loads(report.read_text())
    assert REPORT_KEYS <= set(r)
    assert r["method"] == DEFAULT_METHOD and r["frames"] == list(range(14)) and len(r["rms"]) == 14
    assert r["examples"] == str(path) and r["vertices"] == 2880 and r["controls"] == 20 and r["bones"] == 60
    assert r["train_seconds"]["folds"] == 14 and 0 < r["mean_rms"] < 0.1
    # The predictions were mapped back exactly: their error in the input's own frame is the
    # reported (reference-frame) error, frame by frame.
    for h in range(14):
        assert abs(sd.rms_error(vertices[h], v[h], v[0]) - r["rms"][h]) < 1e-9
    assert _only(tmp_path) == ["pred.npz", "report.json"]


def test_crossval_all_methods_with_train_frames(hand_dir, tmp_path):
    pred, report = tmp_path / "pred.npz", tmp_path / "report.json"
    code, out, err = call("crossval", hand_dir / "examples.npz", "--method", "all", "--bones", BONES,
                          "--train-frames", "0,4,8,12", "--out", pred, "--json", report)
    assert code == 0, err
    r = json.loads(report.read_text())
    assert [m["method"] for m in r["methods"]] == list(METHODS)
    held = [f for f in range(14) if f not in (0, 4, 8, 12)]
    for m in r["methods"]:
        assert REPORT_KEYS - {"examples", "vertices", "controls"} <= set(m)
        assert m["frames"] == held and m["train_seconds"]["folds"] == 1
    assert r["predictions"] == DEFAULT_METHOD and r["best"] in METHODS
    assert r["vertices"] == 2880 and r["controls"] == 20
    with np.load(pred) as z:
        assert z["frames"].tolist() == held
    default = next(m for m in r["methods"] if m["method"] == DEFAULT_METHOD)
    assert all(m in out for m in METHODS) and f"{default['mean_rms']:.5f}" in out


@pytest.mark.parametrize(
    "extra,match",
    [
        (["--train-frames", "0,x"], "--train-frames: 'x' is not a frame number"),
        (["--train-frames", "0,14"], "--train-frames: frame 14 is out of range"),
        (["--train-frames", "0,-1"], "frame -1 is negative"),
        (["--train-frames", "3,3"], "frame 3 is listed twice"),
        (["--train-frames", "0,,2"], "empty entry"),
        (["--train-frames", ",".join(map(str, range(14)))], "nothing is left to predict"),
        (["--method", "nope"], "choose one of " + ", ".join(METHODS) + " or all"),
        (["--bones", "0"], "argument --bones: 0 is out of range"),
        (["--beta", "0"], "argument --beta: 0 is out of range (must be finite, > 0)"),
    ],
)
def test_crossval_rejects_bad_requests_and_leaves_nothing(hand_dir, tmp_path, extra, match):
    code, _, err = call("crossval", hand_dir / "examples.npz", "--train-frames", "0,7", *extra,
                        "--out", tmp_path / "p.npz", "--json", tmp_path / "r.json")
    # A number out of range is a usage error (2); the rest are bad input (1).
    assert code == (2 if "argument --" in match else 1) and match in err and err.count("\n") == 1, err
    assert _only(tmp_path) == []


def test_crossval_rejects_bad_output_names(hand_dir, tmp_path):
    ex = hand_dir / "examples.npz"
    for out, js, match in [("p.txt", "r.json", "--out"), ("p.npz", "r.txt", "--json"), ("p.npz", "no/r.json", "does not exist")]:
        code, _, err = call("crossval", ex, "--out", tmp_path / out, "--json", tmp_path / js)
        assert code == 1 and match in err, err
    assert _only(tmp_path) == []


def test_bench_writes_the_documented_keys(hand_dir, tmp_path):
    out = tmp_path / "bench.json"
    p = run("bench", hand_dir / "examples.npz", "--bones", BONES, "--frames", "5", "--upsample", "1", "--json", out)
    assert p.returncode == 0, p.stderr
    r = json.loads(out.read_text())
    assert {"vertices", "bones", "train_seconds", "synth_ms", "method", "examples", "frames", "cpu_count",
            "platform"} <= set(r)
    assert r["vertices"] == 11514 and r["bones"] == 60 and r["frames"] == 5 and r["upsample"] == 1
    assert r["method"] == DEFAULT_METHOD and r["examples"] == str(hand_dir / "examples.npz")
    assert {"rotations", "translations", "skinning", "total"} <= set(r["synth_ms"])
    # The total is the median of per-frame sums of the stages: never below any stage's median,
    # and its minimum never below the sum of the stages' minima (inequalities that hold
    # whatever the machine's load, unlike a ratio of timings).
    stage_medians = [v for k, v in r["synth_ms"].items() if k != "total"]
    assert 0 < max(stage_medians) <= r["synth_ms"]["total"] * (1 + 1e-12)
    stage_minima = sum(v for k, v in r["synth_ms_min"].items() if k != "total")
    assert stage_minima <= r["synth_ms_min"]["total"] * (1 + 1e-12)
    assert "written to" in p.stdout and _only(tmp_path) == ["bench.json"]
    assert run("info", out).stdout.startswith("bench.json: benchmark: method")


def test_run_bench_poses_are_novel_interpolations(hand_dir):
    from sparsedeform.bench import interpolated_poses, run_bench

    c = np.arange(3 * 2 * 3, dtype=float).reshape(3, 2, 3)
    poses = interpolated_poses(c, 4)  # at s = 0.25, 0.75, 1.25, 1.75
    np.testing.assert_allclose(poses[0], 0.75 * c[0] + 0.25 * c[1])
    np.testing.assert_allclose(poses[3], 0.25 * c[1] + 0.75 * c[2])
    r = run_bench(hand_dir / "examples.npz", method="ridge", frames=3)
    assert r["bones"] == 0 and r["vertices"] == 2880 and r["synth_ms"]["total"] >= 0


@pytest.mark.parametrize(
    "extra,match",
    [
        (["--frames", "0"], "argument --frames: 0 is out of range (must be at least 1)"),
        (["--upsample", "5"], "argument --upsample: 5 is out of range (must be in 0..4)"),
        (["--rounds", "0", "--compare", "elsewhere"], "argument --rounds: 0 is out of range"),
        (["--method", "nope"], "unknown method 'nope'"),
    ],
)
def test_bench_rejects_bad_requests(hand_dir, tmp_path, extra, match):
    code, _, err = call("bench", hand_dir / "examples.npz", *extra, "--json", tmp_path / "b.json")
    assert code == (2 if "argument --" in match else 1) and match in err, err
    assert _only(tmp_path) == []


def test_demo_runs_end_to_end(tmp_path):
    out = tmp_path / "demo"
    p = run("demo", "--out", out, "--resolution", "small")
    assert p.returncode == 0, p.stderr
    # preview.png only where the viewer is installed (sparsedeform.viewer.render_preview)
    assert [f for f in _only(out) if f != "preview.png"] == ["hand", "hand.model", "report.json", "synth.npz", "synth_detailed.npz"]
    r = json.loads((out / "report.json").read_text())
    for key in ("method", "bones", "train_seconds", "synth_ms_per_frame", "rms", "lbs_fit_error"):
        assert key in r
    assert r["method"] == DEFAULT_METHOD and r["vertices"] == 2880 and r["track_frames"] == 120
    with np.load(out / "synth.npz") as z, np.load(out / "hand" / "truth.npz") as t:
        synth, truth = z["vertices"], t["vertices"]
    assert synth.shape == truth.shape == (120, 2880, 3)
    reference = sd.load_examples(out / "hand" / "examples.npz").vertices[0]
    rms = [sd.rms_error(a, b, reference) for a, b in zip(synth, truth)]
    np.testing.assert_allclose(r["rms"]["per_frame"], rms, rtol=1e-12)
    assert r["rms"]["mean"] == pytest.approx(np.mean(rms)) and r["rms"]["max"] == pytest.approx(np.max(rms))
    assert r["rms"]["mean"] < 0.03  # novel poses within 3 % of the hand's length on average
    assert Model.load(out / "hand.model").to_bytes() == Model.fit(
        sd.load_examples(out / "hand" / "examples.npz"), align=False,
        details=out / "hand" / "details.npz").to_bytes()  # deterministic
    # The detailed track: its normals are closer to the high-res truth with predicted details.
    d = r["details"]["modes"]
    assert d["predicted"]["mean_normal_angle"] < min(d["static"]["mean_normal_angle"], d["none"]["mean_normal_angle"])
    with np.load(out / "synth_detailed.npz") as z, np.load(out / "hand" / "truth.npz") as t:
        assert z["vertices"].shape == t["vertices_high"].shape
    assert "RMS error vs truth" in p.stdout and "LBS fitting error" in p.stdout
    assert run("info", out).returncode == 0
