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


def _stub():
    import ast

    tree = ast.parse((ROOT / "python" / "sparsedeform" / "_core.pyi").read_text(encoding="utf-8"))
    names, classes = set(), {}
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            names.add(node.target.id)
        if isinstance(node, ast.ClassDef):
            classes[node.name] = {n.name if isinstance(n, ast.FunctionDef) else n.target.id
                                  for n in node.body if isinstance(n, (ast.FunctionDef, ast.AnnAssign))}
    return names, classes


def test_the_type_stub_parses_and_names_what_the_extension_has():
    from sparsedeform import _core

    names, classes = _stub()
    public = {n for n in dir(_core) if not n.startswith("_")} | {"__version__"}
    # Every extension name has a stub; the stub's extra classes are the option dicts.
    assert public <= names, sorted(public - names)
    assert names - public == {"ModelOptions", "DetailOptions", "RegisterOptions"}
    for cls in ("Model", "Geodesic", "Skeleton"):
        members = {n for n in dir(getattr(_core, cls)) if not n.startswith("_")}
        assert members == classes[cls] - {"__init__"}, (cls, sorted(members ^ (classes[cls] - {"__init__"})))
    # The registration options dict is the core's defaults plus with_scale.
    assert classes["RegisterOptions"] == set(_core.fit_defaults()) | {"with_scale"}
    # Each option dict names exactly the fields of the bindings' struct it is extracted into.
    import re

    source = (ROOT / "crates" / "sparsedeform-py" / "src" / "lib.rs").read_text(encoding="utf-8")
    for stub, rust in (("ModelOptions", "ModelArgs"), ("DetailOptions", "DetailArgs"), ("RegisterOptions", "RegisterArgs")):
        body = re.search(r"struct " + rust + r" \{(.*?)\n\}", source, re.S)
        assert body, rust
        fields = set(re.findall(r"^\s*(\w+):", body.group(1), re.M))
        assert fields == classes[stub], (stub, sorted(fields ^ classes[stub]))
