"""The command line starts fast: importing the package loads none of the heavy dependencies.

trimesh, scipy and scikit-image each take a large part of a second to import; they are
imported inside the functions that use them. Checked in a fresh interpreter through
``sys.modules`` (not a timing, which load would make flaky).
"""

import subprocess
import sys

import pytest

import sparsedeform as sd

HEAVY = ("trimesh", "scipy", "skimage", "tqdm", "c3d", "fast_simplification", "pxr", "matplotlib")

PROBE = """
import sys
{code}
heavy = {heavy!r}
print("LOADED:" + ",".join(sorted(m for m in sys.modules if m.split(".")[0] in heavy)))
"""


def _loaded_after(code: str) -> list[str]:
    out = subprocess.run([sys.executable, "-c", PROBE.format(code=code, heavy=HEAVY)],
                         capture_output=True, text=True, check=True)
    line = [x for x in out.stdout.splitlines() if x.startswith("LOADED:")][-1]
    return [m for m in line[len("LOADED:"):].split(",") if m]


def test_import_loads_no_heavy_dependency():
    assert _loaded_after("import sparsedeform") == []


@pytest.mark.parametrize("argv", [["--help"], ["train", "--help"], ["animate", "--help"], ["register", "--help"]])
def test_cli_help_loads_no_heavy_dependency(argv):
    code = f"""
from sparsedeform.cli import main
try:
    main({argv!r})
except SystemExit:
    pass
"""
    assert _loaded_after(code) == []


def test_probe_sees_a_heavy_import(tmp_path):
    # The probe can fail: reading a mesh file does import trimesh, where it is needed.
    obj = tmp_path / "tri.obj"
    obj.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    assert "trimesh" in _loaded_after(f"import sparsedeform as sd\nsd.load_mesh({str(obj)!r})")


def test_info_on_a_model_loads_no_heavy_dependency(examples, tmp_path):
    path = tmp_path / "hand.model"
    sd.Model.fit(examples).save(path)
    code = f"""
from sparsedeform.cli import main
assert main(["info", {str(path)!r}]) == 0
"""
    assert _loaded_after(code) == []
