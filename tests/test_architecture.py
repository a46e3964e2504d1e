"""The layering the design depends on: the core crate stays pure Rust."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN = ("pyo3", "numpy", "egui", "eframe", "wgpu", "winit")


@pytest.mark.skipif(shutil.which("cargo") is None, reason="cargo is not installed")
def test_core_crate_has_no_ui_or_python_dependencies():
    out = subprocess.run(
        ["cargo", "tree", "-p", "sparsedeform", "-e", "normal", "--prefix", "none", "--offline"],
        cwd=ROOT, capture_output=True, text=True, check=True,
    ).stdout
    crates = {line.split()[0] for line in out.splitlines() if line.strip()}
    assert "faer" in crates  # the tree was really listed
    assert not crates.intersection(FORBIDDEN), sorted(crates.intersection(FORBIDDEN))
