"""The documentation stays true: the examples run, the docs build strictly, the API reference
lists every public name, the commands the README and the docs show exist, and the quick-start
script does what the README's quick start says.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

import sparsedeform as sd
from sparsedeform.cli import _parser

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
DOC_FILES = [ROOT / "README.md"] + sorted((ROOT / "docs").rglob("*.md"))

# What each example must leave in its work folder (a new example needs a line here).
EXAMPLE_OUTPUTS = {
    "quickstart.py": ["quickstart/hand.model", "quickstart/frames.npz", "quickstart/crossval.json",
                      "quickstart/frame0.obj", "quickstart/hand2.model", "quickstart/hand.glb"],
    "train_from_obj_folder.py": ["poses/fist.obj", "controls.txt", "model.model", "pose3.obj"],
    "compare_methods.py": [],
    "drive_from_c3d.py": ["take.c3d", "markers.json", "take.npz"],
    "register_scans.py": ["registered.npz", "markers/scan3.csv"],
    "batch_to_usd.py": [],
}
# Arguments that keep an example short in the test (fewer methods to cross-validate).
EXAMPLE_ARGS = {"compare_methods.py": ["--methods", "geometry-stretch,ridge"]}


def _built_viewer():
    """The viewer binary `cargo test --release --workspace` built (CI builds it before pytest), or None."""
    named = os.environ.get("SPARSEDEFORM_VIEWER")
    if named:
        return Path(named)
    target = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target"))
    binary = target / "release" / "sparsedeform-viewer"
    return binary if binary.is_file() else None


def _example_scripts() -> list[str]:
    return sorted(p.name for p in EXAMPLES.glob("*.py") if not p.name.startswith("_"))


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """One work folder for every example, so the small demo hand is generated once."""
    return tmp_path_factory.mktemp("examples")


def test_every_example_is_listed():
    assert sorted(EXAMPLE_OUTPUTS) == _example_scripts()


@pytest.mark.parametrize("script", _example_scripts())
def test_example_runs(script, work):
    # The quick start works in its own folder (work/quickstart), the others share work/out.
    base = work if script == "quickstart.py" else work / "out"
    target = base / "quickstart" if script == "quickstart.py" else base
    env = dict(os.environ)
    expected = list(EXAMPLE_OUTPUTS[script])
    viewer = _built_viewer()
    if script == "quickstart.py" and viewer is not None:  # then the README's screenshot line runs too
        env["SPARSEDEFORM_VIEWER"] = str(viewer)
        expected.append("quickstart/frame.png")
    if script == "compare_methods.py" and importlib.util.find_spec("matplotlib") is not None:
        expected.append("methods.png")  # the plot is optional: drawn only with matplotlib
    out = subprocess.run([sys.executable, str(EXAMPLES / script), "--work", str(target)] + EXAMPLE_ARGS.get(script, []),
                         cwd=work, capture_output=True, text=True, timeout=900, env=env)
    assert out.returncode == 0, f"{script} failed:\n{out.stdout}\n{out.stderr}"
    for name in expected:
        assert (base / name).is_file(), f"{script} did not write {name}:\n{out.stdout}"


def test_batch_to_usd_writes_usd_when_usd_core_is_installed(work):
    pytest.importorskip("pxr")
    out = subprocess.run([sys.executable, str(EXAMPLES / "batch_to_usd.py"), "--work", str(work / "usd")],
                         cwd=work, capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr
    text = (work / "usd" / "frames.usda").read_text()
    assert "timeSamples" in text or "TimeSamples" in text


# ------------------------------------------------------------------ the docs site

@pytest.fixture(scope="module")
def site(tmp_path_factory):
    if importlib.util.find_spec("mkdocs") is None or importlib.util.find_spec("mkdocstrings") is None:
        pytest.skip("mkdocs/mkdocstrings are not installed (pip install '.[docs]')")
    out = tmp_path_factory.mktemp("site")
    run = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(out)],
                         cwd=ROOT, capture_output=True, text=True, timeout=900)
    return run, out


def test_docs_build_without_warnings(site):
    run, _ = site
    assert run.returncode == 0, run.stdout + run.stderr
    assert "WARNING" not in run.stderr, run.stderr


def test_api_reference_lists_every_public_name(site):
    _, out = site
    html = (out / "api" / "index.html").read_text()
    missing = [name for name in sd.__all__ if f'id="sparsedeform.{name}"' not in html]
    assert not missing, f"docs/api.md does not document: {missing}"


def test_cli_reference_has_every_command(site):
    _, out = site
    html = (out / "cli" / "index.html").read_text()
    for path in _command_paths(_parser()):
        title = " ".join(("sparsedeform",) + path)
        assert f"<code>{title}</code>" in html, f"the CLI reference lacks {title}"


# ------------------------------------------------------------------ commands in the docs

def _command_paths(parser: argparse.ArgumentParser, prefix: tuple = ()):
    yield prefix
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _command_paths(sub, prefix + (name,))


def _subcommands(parser: argparse.ArgumentParser) -> dict:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


# `sparsedeform WORD [WORD]` at the start of a piece of code or after a shell separator;
# not `import sparsedeform as sd`, `python -m sparsedeform.render` or `sparsedeform-viewer`.
COMMAND = re.compile(r"(?:^|&&|\|\||;|\$|\()\s*sparsedeform[ \t]+([a-z][\w-]*)(?:[ \t]+([a-z][\w-]*))?")


def _code_pieces(text: str):
    """Every line of fenced code and every inline code span of a Markdown text."""
    fenced = re.compile(r"^```[^\n]*\n(.*?)^```", re.MULTILINE | re.DOTALL)
    for block in fenced.findall(text):
        yield from block.splitlines()
    for span in re.findall(r"`([^`\n]+)`", fenced.sub("", text)):
        yield span


def _unknown_commands(text: str, parser: argparse.ArgumentParser) -> list[str]:
    top = _subcommands(parser)
    bad = []
    for piece in _code_pieces(text):
        for first, second in COMMAND.findall(piece):
            if first not in top:
                bad.append(f"sparsedeform {first}")
            elif _subcommands(top[first]) and second not in _subcommands(top[first]):
                bad.append(f"sparsedeform {first} {second}")
    return bad


def _bash_lines(text: str):
    for lang, block in re.findall(r"^```(\w*)\n(.*?)^```", text, re.MULTILINE | re.DOTALL):
        if lang == "bash":
            yield from (line for line in block.splitlines() if line.startswith("sparsedeform "))


@pytest.mark.parametrize("doc", DOC_FILES, ids=lambda p: str(p.relative_to(ROOT)))
def test_commands_in_docs_exist(doc):
    parser = _parser()
    assert _unknown_commands(doc.read_text(), parser) == []
    # Full command lines in bash blocks are real commands: every option must parse.
    for line in _bash_lines(doc.read_text()):
        try:
            parser.parse_args(shlex.split(line, comments=True)[1:])
        except SystemExit:
            pytest.fail(f"{doc.name}: `{line}` does not parse")


def _viewer_options(text: str) -> set[str]:
    """The ``--options`` given to ``sparsedeform-viewer`` in a Markdown text's code."""
    found = set()
    for piece in _code_pieces(text):
        for tail in re.findall(r"sparsedeform-viewer\b(.*)", piece):
            found.update(re.findall(r"(?<![\w-])--[a-z][\w-]*", tail))
    return found


def test_viewer_options_in_docs_exist():
    source = (ROOT / "viewer" / "src" / "cli.rs").read_text()
    used = set().union(*(_viewer_options(doc.read_text()) for doc in DOC_FILES))
    assert "--screenshot" in used  # the docs do show viewer commands
    unknown = sorted(o for o in used if f'"{o}"' not in source)
    assert unknown == [], f"the docs give sparsedeform-viewer options it does not have: {unknown}"


def test_command_check_catches_a_wrong_command():
    parser = _parser()
    text = "Run `sparsedeform frobnicate x` or\n```bash\nsparsedeform controls shuffle A\nsparsedeform train A -o m\n```\n"
    assert sorted(_unknown_commands(text, parser)) == ["sparsedeform controls shuffle", "sparsedeform frobnicate"]
    assert _unknown_commands("`import sparsedeform as sd`, `python -m sparsedeform.render`, "
                             "`sparsedeform-viewer M`", parser) == []


# ------------------------------------------------------------------ the quick start

def _readme_quick_start() -> str:
    text = (ROOT / "README.md").read_text()
    start = text.index("## Quick start")
    end = text.index("\n## ", start + 1)
    return text[start:end]


def _code_lines(block: str) -> list[str]:
    lines = []
    for line in block.splitlines():
        code = re.sub(r"\s+#.*$", "", line).strip()
        if code and not code.startswith("#"):
            lines.append(code)
    return lines


def test_quickstart_script_does_what_the_readme_says():
    section = _readme_quick_start()
    blocks = re.findall(r"^```(\w*)\n(.*?)^```", section, re.MULTILINE | re.DOTALL)
    assert [lang for lang, _ in blocks] == ["bash", "python", "bash"]
    script = set(_code_lines((EXAMPLES / "quickstart.py").read_text()))
    for _, block in blocks:
        for line in _code_lines(block):
            assert line in script, f"the README's quick start has `{line}`, examples/quickstart.py does not"


def _anchor(heading: str) -> str:
    """GitHub's (and mkdocs' toc) anchor of a Markdown heading."""
    text = re.sub(r"[`*]", "", heading.strip().lower())
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def test_readme_links_resolve():
    text = (ROOT / "README.md").read_text()
    links = re.findall(r"\]\(([^)\s]+)\)", text)
    assert links
    for link in links:
        if "://" in link:
            continue
        path, _, anchor = link.partition("#")
        target = ROOT / path
        assert target.exists(), f"README links to {path}, which does not exist"
        if anchor:
            headings = re.findall(r"^#+ (.*)$", target.read_text(), re.MULTILINE)
            assert anchor in {_anchor(h) for h in headings}, f"README links to {link}: no such heading"


def test_readme_is_short():
    assert len((ROOT / "README.md").read_text().splitlines()) < 200
