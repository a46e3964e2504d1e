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
    assert not out.exists()
    assert not [x for x in tmp_path.iterdir() if x.name.startswith(".")]  # no temp files left
