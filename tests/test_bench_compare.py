"""The side-by-side benchmark (`sparsedeform bench --compare`, `sparsedeform.bench_compare`):
both builds time the same model and poses and agree on the meshes; bad input is an error."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from sparsedeform.bench_compare import format_table, resolve_python, run_compare
from sparsedeform.errors import InputError


def test_this_build_against_itself(examples):
    # The other build is this one: the meshes must agree exactly and every stage is timed.
    r = run_compare(examples, sys.executable, bones=40, frames=2, rounds=2, details="smooth", subdivisions=1)
    assert r["max_difference_over_bbox"] == 0.0
    # The same package file on both sides: the report says the ratios time one build twice.
    assert r["same_build"] is True and r["this"]["file"] == r["other"]["file"]
    assert format_table(r).startswith("warning: both builds import the same sparsedeform")
    assert r["detailed_vertices"] == 11514 and r["vertices"] == 2880
    for kind, stages in (("base", {"rotations", "translations", "skinning"}),
                         ("detailed", {"rotations", "translations", "skinning", "subdivide", "normals_displace"})):
        assert stages | {"total", "wall"} == set(r[kind]["ratio"]), r[kind]
        assert all(v > 0 for v in r[kind]["this_ms"].values())
    assert "| normals_displace |" in format_table(r)


def test_the_cli_writes_the_report(hand_dir, tmp_path):
    out = tmp_path / "c.json"
    p = subprocess.run([sys.executable, "-m", "sparsedeform.cli", "bench", str(hand_dir / "examples.npz"), "--bones", "40",
                        "--frames", "2", "--rounds", "1", "--compare", sys.executable, "--json", str(out)],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    r = json.loads(out.read_text())
    assert r["max_difference_over_bbox"] == 0.0 and "detailed" not in r
    assert "| total |" in p.stdout
    assert r["same_build"] is True and "warning: both builds import the same sparsedeform" in p.stderr


def test_same_build_is_told_apart_by_the_package_file(tmp_path):
    from sparsedeform.bench_compare import _same_package
    a, b = tmp_path / "a" / "__init__.py", tmp_path / "b" / "__init__.py"
    assert _same_package({"file": str(a)}, {"file": str(tmp_path / "a" / ".." / "a" / "__init__.py")})
    assert not _same_package({"file": str(a)}, {"file": str(b)})
    assert not _same_package({"file": str(a)}, {})  # an old worker that does not say


def test_bad_input_is_an_error(examples, tmp_path):
    with pytest.raises(InputError, match="not a Python executable"):
        resolve_python(tmp_path / "nowhere")
    with pytest.raises(InputError, match="without bin/python"):
        resolve_python(tmp_path)
    with pytest.raises(InputError, match="rounds"):
        run_compare(examples, sys.executable, rounds=0)
    # A Python without sparsedeform: the worker fails and the error says which build.
    venv = tmp_path / "bare"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    with pytest.raises(InputError, match="other build"):
        run_compare(examples, venv, bones=40, frames=1, rounds=1)
