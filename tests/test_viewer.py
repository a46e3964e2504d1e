"""`sparsedeform view`: finding and launching the native viewer, and its error paths."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest


def run(*args, env=None):
    p = subprocess.run([sys.executable, "-m", "sparsedeform.cli", *map(str, args)],
                       capture_output=True, text=True, env=env)
    assert "Traceback" not in p.stderr, p.stderr
    return p


def environment(**changes):
    env = dict(os.environ)
    env.pop("SPARSEDEFORM_VIEWER", None)
    env.update(changes)
    return env


@pytest.fixture()
def model_file(tmp_path):
    path = tmp_path / "some.model"
    path.write_bytes(b"placeholder: the viewer validates the content")
    return path


def test_view_without_the_viewer_names_the_install_command(model_file, tmp_path):
    # A PATH with only the Python interpreter's folder: no sparsedeform-viewer on it.
    lone = tmp_path / "bin"
    lone.mkdir()
    p = run("view", model_file, env=environment(PATH=str(lone)))
    assert p.returncode == 1
    assert "sparsedeform-viewer" in p.stderr and "cargo install --locked --path viewer" in p.stderr


def test_view_with_a_bad_viewer_variable(model_file, tmp_path):
    p = run("view", model_file, env=environment(SPARSEDEFORM_VIEWER=str(tmp_path / "nope")))
    assert p.returncode == 1
    assert "SPARSEDEFORM_VIEWER" in p.stderr and "not an executable file" in p.stderr


def test_view_with_a_missing_model(tmp_path):
    p = run("view", tmp_path / "missing.model", env=environment())
    assert p.returncode == 1
    assert "missing.model: no such file" in p.stderr


@pytest.mark.skipif(sys.platform == "win32", reason="the stand-in viewer is a shell script")
def test_view_passes_the_files_and_the_exit_code_through(model_file, tmp_path):
    fake = tmp_path / "fake-viewer"
    log = tmp_path / "args.txt"
    fake.write_text(f'#!/bin/sh\nprintf "%s\\n" "$@" > "{log}"\nexit 3\n')
    fake.chmod(0o755)
    track = tmp_path / "t.npz"
    track.write_bytes(b"")
    p = run("view", model_file, track, "--ik", "skeleton.json", env=environment(SPARSEDEFORM_VIEWER=str(fake)))
    assert p.returncode == 3
    assert log.read_text().split("\n")[:4] == [str(model_file), str(track), "--ik", "skeleton.json"]
    p = run("view", model_file, "--synthesis", "cpu", env=environment(SPARSEDEFORM_VIEWER=str(fake)))
    assert p.returncode == 3
    assert log.read_text().split("\n")[:3] == [str(model_file), "--synthesis", "cpu"]
    p = run("view", model_file, "--synthesis", "tpu", env=environment(SPARSEDEFORM_VIEWER=str(fake)))
    assert p.returncode == 2


def test_render_preview_never_raises(model_file, tmp_path, monkeypatch):
    from sparsedeform.viewer import render_preview

    monkeypatch.setenv("PATH", str(tmp_path))
    monkeypatch.delenv("SPARSEDEFORM_VIEWER", raising=False)
    note = render_preview(model_file, model_file, tmp_path / "p.png")
    assert note.startswith("preview skipped:") and "cargo install" in note
    if sys.platform != "win32":
        fake = tmp_path / "fails"
        fake.write_text('#!/bin/sh\necho "sparsedeform-viewer: error: broken model" >&2\nexit 1\n')
        fake.chmod(0o755)
        monkeypatch.setenv("SPARSEDEFORM_VIEWER", str(fake))
        assert render_preview(model_file, model_file, tmp_path / "p.png") == "preview failed: sparsedeform-viewer: error: broken model"
    assert not (tmp_path / "p.png").exists()
