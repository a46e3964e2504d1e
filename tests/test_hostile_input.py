"""Hostile and careless input (issue 18): every case ends in one clean line naming the problem
and a non-zero exit, with no traceback, nothing written or changed, and bounded memory.

The files are small and generated here; the few cases that could allocate gigabytes run in
a subprocess whose peak resident memory is measured (and whose address space is capped, so a
regression fails instead of exhausting the machine).
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import signal
import struct
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

import sparsedeform as sd
from sparsedeform.cli import main
from sparsedeform.errors import FormatError, InputError, NumericalError
from sparsedeform.model import Model

PEAK_LIMIT = 1536 << 20  # 1.5 GB, the acceptance bound

# Runs the CLI, then reports its own peak resident memory on the last stderr line.
_MEASURED = (
    "import resource, sys\n"
    "from sparsedeform.cli import main\n"
    "code = main(sys.argv[1:])\n"
    "sys.stderr.write('\\nPEAK %d\\n' % (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024))\n"
    "sys.exit(code)\n"
)


def _cap_address_space():
    import resource

    resource.setrlimit(resource.RLIMIT_AS, (6 << 30, 6 << 30))


def measured(*args, timeout=120):
    """(exit code, stderr without the PEAK line, peak bytes) of the CLI in a fresh process."""
    p = subprocess.run([sys.executable, "-c", _MEASURED, *map(str, args)], capture_output=True, text=True,
                       timeout=timeout, preexec_fn=_cap_address_space)
    err, _, peak = p.stderr.rpartition("\nPEAK ")
    assert peak, p.stderr
    return p.returncode, err.strip(), int(peak)


def call(*args):
    """(exit code, stdout, stderr) of the CLI run in this process."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in args])
    return code, out.getvalue(), err.getvalue()


def clean_error(code, err, *words, exit_code=1):
    """One stderr line naming the problem, the expected non-zero exit, no traceback."""
    assert code == exit_code, (code, err)
    assert "Traceback" not in err and err.strip().count("\n") == 0, err
    assert err.startswith("sparsedeform"), err
    for w in words:
        assert w in err, (w, err)


def snapshot(folder: Path) -> dict[str, str]:
    """Every file under ``folder`` by its content hash."""
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


# ----------------------------------------------------------------------------- small inputs


def _bar(rings=9, angle=0.0, dx=0.0):
    """A closed square tube along x, its right half bent by ``angle`` about z."""
    v = []
    for i in range(rings):
        x = i / (rings - 1) * 2 - 1
        a = angle if x > 0 else 0.0
        for y, z in ((-0.1, -0.1), (0.1, -0.1), (0.1, 0.1), (-0.1, 0.1)):
            px = max(x, 0.0)
            v.append([dx + min(x, 0.0) + np.cos(a) * px - np.sin(a) * y, np.sin(a) * px + np.cos(a) * y, z])
    f = []
    for i in range(rings - 1):
        for k in range(4):
            a, b = 4 * i + k, 4 * i + (k + 1) % 4
            f += [[a, b, b + 4], [a, b + 4, a + 4]]
    last = 4 * (rings - 1)
    f += [[0, 2, 1], [0, 3, 2], [last, last + 1, last + 2], [last, last + 2, last + 3]]
    return np.array(v), np.array(f)


CONTROLS = [0, 2, 16, 32, 34]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A tiny example set, its model, a track and a skeleton on disk."""
    d = tmp_path_factory.mktemp("hostile")
    faces = _bar()[1]
    vertices = np.stack([_bar(angle=a)[0] for a in (0.0, 0.5, 1.0, -0.6)])
    sd.save_examples(d / "ex.npz", sd.ExampleSet(vertices, faces, controls=CONTROLS))
    model = Model.fit(sd.load_examples(d / "ex.npz"), bones=3, kc=3, kp=3)
    model.save(d / "m.model")
    track = sd.Track(np.stack([vertices[i][CONTROLS] for i in (0, 1, 2)]), np.ones((3, 5), bool), 24.0)
    sd.save_track(d / "t.npz", track)
    sd.save_track(d / "t.csv", track)
    skeleton = {"format": "sparsedeform-skeleton", "version": 1,
                "joints": [{"name": f"j{i}", "control": i, "parent": None if i == 0 else i - 1, "type": "ball"}
                           for i in range(5)],
                "end_effectors": [0, 4]}
    (d / "skeleton.json").write_text(json.dumps(skeleton))
    return d


def _field(data: bytes, tag: bytes) -> int:
    return 28 + data[28:].index(tag)


def _reseal(data: bytearray) -> bytes:
    """The model file with its header's payload length and checksum recomputed."""
    payload = bytes(data[28:])
    h = 0xcbf29ce484222325
    for b in payload:
        h = ((h ^ b) * 0x100000001b3) & 0xFFFFFFFFFFFFFFFF
    data[12:20] = struct.pack("<Q", len(payload))
    data[20:28] = struct.pack("<Q", h)
    return bytes(data)


# ----------------------------------------------------------------------------- item 1


def test_crafted_weight_counts_with_a_valid_checksum_are_refused(files, tmp_path):
    data = bytearray((files / "m.model").read_bytes())
    at = _field(data, b"WCNT") + 12
    for k in range(2):  # +2^63 twice: the sum wraps back to the true total
        (c,) = struct.unpack_from("<Q", data, at + 8 * k)
        struct.pack_into("<Q", data, at + 8 * k, (c + (1 << 63)) % (1 << 64))
    bad = tmp_path / "bad.model"
    bad.write_bytes(_reseal(data))
    clean_error(*call("info", bad)[::2], "skinning weights")
    code, err, peak = measured("synth", bad, files / "t.npz", "-o", tmp_path / "out.npz")
    clean_error(code, err, "skinning weights")
    assert peak < PEAK_LIMIT and not (tmp_path / "out.npz").exists()


# ----------------------------------------------------------------------------- item 2


def test_a_csv_claiming_millions_of_frames_is_refused_small(tmp_path):
    p = tmp_path / "claim.csv"
    p.write_text("# fps=30 points=1 frames=15000000\nframe,point,x,y,z\n0,0,1,2,3\n")
    assert p.stat().st_size == 62
    code, err, peak = measured("info", p)
    clean_error(code, err, "claims 15000000 frames")
    assert peak < PEAK_LIMIT
    for head, word in (("points=1 frames=1e308", "'1e308' is not an integer"),
                       ("points=7.5 frames=1", "'7.5' is not an integer")):
        p.write_text(f"# fps=30 {head}\nframe,point,x,y,z\n0,0,1,2,3\n")
        clean_error(*call("info", p)[::2], word)


def _npz_with(path: Path, members: dict[str, bytes | tuple[np.ndarray, int]], *, compress=True):
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED) as z:
        for name, data in members.items():
            if isinstance(data, bytes):
                z.writestr(name, data)
            else:
                buf = io.BytesIO()
                np.save(buf, data[0])
                z.writestr(name, buf.getvalue())


def _npy_header(shape, dtype="<f8") -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": dtype, "fortran_order": False, "shape": shape})
    return buf.getvalue()


def test_a_zip_bomb_and_a_lying_npy_header_are_refused_small(files, tmp_path):
    faces = np.load(files / "ex.npz")["faces"]
    # 86 MB of zeros that deflate to well under 1 MB.
    bomb = tmp_path / "bomb.npz"
    frames = 100_000  # of 36 vertices: 86.4 MB of float64, a consistent header
    with zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as z:
        with z.open("vertices.npy", "w", force_zip64=True) as m:
            m.write(_npy_header((frames, 36, 3)))
            chunk = bytes(36 * 3 * 8 * 10_000)
            for _ in range(frames // 10_000):
                m.write(chunk)
        buf = io.BytesIO()
        np.save(buf, faces)
        z.writestr("faces.npy", buf.getvalue())
    assert bomb.stat().st_size < 4 << 20
    out = tmp_path / "out"
    out.mkdir()
    code, err, peak = measured("info", bomb)
    clean_error(code, err, "zip bomb")
    assert peak < PEAK_LIMIT
    code, err, peak = measured("train", bomb, "-o", out / "m.model")
    clean_error(code, err, "zip bomb")
    assert peak < PEAK_LIMIT and snapshot(out) == {}
    # A header claiming 22 GiB over a few bytes of data.
    liar = tmp_path / "liar.npz"
    _npz_with(liar, {"vertices.npy": _npy_header((1_000_000_000, 3)) + bytes(64), "faces.npy": (faces, 0)},
              compress=False)
    code, err, peak = measured("info", liar)
    clean_error(code, err, "claims shape (1000000000, 3)", "holds")
    assert peak < PEAK_LIMIT


def test_unused_archive_members_are_never_read(files, tmp_path):
    t = tmp_path / "t.npz"
    with zipfile.ZipFile(files / "t.npz") as src, zipfile.ZipFile(t, "w") as dst:
        for info in src.infolist():
            dst.writestr(info, src.read(info))
        # Garbage that fails its CRC if anything decompressed it.
        info = zipfile.ZipInfo("junk.npy")
        info.compress_type = zipfile.ZIP_STORED
        dst.writestr(info, b"x" * 1000)
    with open(t, "r+b") as fh:
        data = fh.read()
        at = data.rindex(b"x" * 1000)
        fh.seek(at)
        fh.write(b"y")
    track = sd.load_track(t)
    assert track.n_frames == 3 and track.n_points == 5


# ----------------------------------------------------------------------------- item 3


def test_a_piece_without_controls_is_refused_at_training(files, tmp_path):
    v0, f0 = _bar()
    v1, f1 = _bar(dx=5.0)
    faces = np.vstack([f0, f1 + len(v0)])
    vertices = np.stack([np.vstack([_bar(angle=a)[0], v1]) for a in (0.0, 0.5, 1.0)])
    sd.save_examples(tmp_path / "two.npz", sd.ExampleSet(vertices, faces, controls=CONTROLS))
    code, _, err = call("train", tmp_path / "two.npz", "--bones", "3", "--kc", "3", "--kp", "3",
                        "-o", tmp_path / "m.model")
    clean_error(code, err, f"piece 1 ({len(v1)} vertices, e.g. vertex {len(v0)}) has no control point",
                "add a control point")
    assert not (tmp_path / "m.model").exists()


def test_a_model_whose_synthesis_overflows_raises_numerical_error(files, tmp_path):
    # A ridge model whose stored examples are all 1e308: finite, so it loads, but any pose
    # away from the examples blends them past the largest float.
    ridge = Model.fit(sd.load_examples(files / "ex.npz"), method="ridge")
    data = bytearray(ridge.to_bytes())
    p = data.index(b"VEXM")
    (n,) = struct.unpack_from("<Q", data, p + 4)
    struct.pack_into(f"<{n}d", data, p + 12, *([1e308] * n))
    bad = tmp_path / "nan.model"
    bad.write_bytes(_reseal(data))
    model = Model.load(bad)
    controls = model.rest[model.controls] * 50.0
    with pytest.raises(NumericalError, match="non-finite vertex"):
        model.synthesize(controls)
    track = sd.Track(controls[None], np.ones((1, 5), bool), 24.0)
    sd.save_track(tmp_path / "t.npz", track)
    clean_error(*call("synth", bad, tmp_path / "t.npz", "-o", tmp_path / "out.npz")[::2], "non-finite")
    assert not (tmp_path / "out.npz").exists()


# ----------------------------------------------------------------------------- item 4


def test_a_truncated_c3d_and_a_0xffff_last_frame(files, tmp_path):
    from sparsedeform import tracks

    n = 200
    rng = np.random.default_rng(0)
    track = sd.Track(rng.normal(size=(n, 5, 3)) * 100, np.ones((n, 5), bool), 120.0)
    full = tmp_path / "full.c3d"
    tracks.to_c3d(full, track)
    data = full.read_bytes()
    cut = tmp_path / "cut.c3d"
    cut.write_bytes(data[: len(data) // 2])
    clean_error(*call("info", cut)[::2], "truncated", "header gives 200 frames")
    # 0xFFFF in the header's last-frame word (word 5): POINT:FRAMES gives the count.
    ffff = bytearray(data)
    ffff[8:10] = struct.pack("<H", 0xFFFF)
    (tmp_path / "ffff.c3d").write_bytes(bytes(ffff))
    read = tracks.from_c3d(tmp_path / "ffff.c3d")
    assert read.n_frames == n and read.visible.all()
    np.testing.assert_allclose(read.positions, tracks.from_c3d(full).positions)


# ----------------------------------------------------------------------------- item 5


@pytest.mark.parametrize("name,content,word", [
    ("junk.txt", b"\x00\xff\xfe\x80" * 40, "not UTF-8"),
    ("junk.json", b"\x00\xff\xfe\x80" * 40, "not UTF-8"),
    ("deep.json", b"[" * 100_000 + b"]" * 100_000, "not a readable JSON file"),
    ("report.json", json.dumps({"rms": {}, "track_frames": 3}).encode(), "missing or malformed field"),
    ("bench.json", json.dumps({"synth_ms": 1, "train_seconds": "x", "vertices": 3}).encode(), "malformed field"),
    ("empty.model", b"", "empty"),
    ("short.model", b"SPDFMO", "truncated"),
])
def test_info_on_junk_is_one_line(tmp_path, name, content, word):
    (tmp_path / name).write_bytes(content)
    clean_error(*call("info", tmp_path / name)[::2], word)


def test_bad_arguments_are_refused_at_the_boundary(files, tmp_path):
    out = tmp_path / "o"
    out.mkdir()
    cases = [
        (["controls", "suggest", files / "ex.npz", "-n", "-3"], "argument -n: -3 is out of range"),
        (["controls", "suggest", files / "ex.npz", "-n", "x"], "argument -n: 'x' is not an integer"),
        (["animate", files / "m.model", files / "t.npz", "--fps", "1e15", "-o", out / "a.npz"], "argument --fps"),
        (["animate", files / "m.model", files / "t.npz", "--fps", "nan", "-o", out / "a.npz"], "must be finite"),
        (["register", files / "ex.npz", files / "ex.npz", "--markers", tmp_path, "--stiffness", "1,10",
          "-o", out / "r.npz"], "non-increasing"),
        (["generate", "hand", "--out", out / "h", "--frames", "0"], "argument --frames"),
    ]
    for args, word in cases:
        clean_error(*call(*args)[::2], word, "--help", exit_code=2)
    assert snapshot(out) == {}


def test_bad_skeleton_files_are_one_line_errors(files, tmp_path):
    good = json.loads((files / "skeleton.json").read_text())
    cases = [
        ({**good, "end_effectors": []}, "no end effectors"),
        ({**good, "end_effectors": [0, 2 ** 64]}, "must be an integer index"),
        ({**good, "version": 2}, "unknown skeleton version 2"),
        ({**good, "format": "other"}, "not a skeleton file"),
        ({**good, "joints": [{**good["joints"][0], "type": "hinge"}, *good["joints"][1:]]}, "only ball joints"),
        ({**good, "labels": ["a", "b"]}, "2 labels for 5 control points"),
    ]
    out = tmp_path / "o"
    out.mkdir()
    for data, word in cases:
        (tmp_path / "s.json").write_text(json.dumps(data))
        clean_error(*call("animate", files / "m.model", files / "t.npz", "--ik", tmp_path / "s.json",
                          "-o", out / "a.npz")[::2], word)
    (tmp_path / "s.json").write_text("[" * 100_000 + "]" * 100_000)
    clean_error(*call("animate", files / "m.model", files / "t.npz", "--ik", tmp_path / "s.json",
                      "-o", out / "a.npz")[::2], "recursion limit")
    assert snapshot(out) == {}


def test_an_unexpected_error_asks_for_a_report(files, monkeypatch):
    import sparsedeform.info

    def broken(path):
        raise RuntimeError("a bug")

    monkeypatch.setattr(sparsedeform.info, "describe", broken)
    code, _, err = call("info", files / "m.model")
    clean_error(code, err, "internal error: RuntimeError: a bug", "please report", "--debug", exit_code=3)
    code, _, err = call("info", files / "m.model", "--debug")
    assert code == 3 and "Traceback" in err and "please report" in err


# ----------------------------------------------------------------------------- item 6


def test_outputs_that_resolve_to_inputs_are_refused(files, tmp_path, monkeypatch):
    d = tmp_path / "w"
    d.mkdir()
    for name in ("ex.npz", "t.npz", "m.model", "skeleton.json"):
        (d / name).write_bytes((files / name).read_bytes())
    (d / "frames_0001.obj").write_text("# an input that looks like a frame\n")
    os.link(d / "ex.npz", d / "hard.npz")
    before = snapshot(d)
    monkeypatch.chdir(d)
    cases = [
        ["train", "ex.npz", "-o", "ex.npz"],
        ["train", "ex.npz", "-o", "./sub/../hard.npz"],
        ["crossval", "ex.npz", "--out", "ex.npz", "--json", "r.json"],
        ["crossval", "ex.npz", "--out", "p.npz", "--json", "ex.npz"],
        ["animate", "m.model", "t.npz", "-o", "t.npz"],
        ["animate", "m.model", "t.npz", "--ik", "skeleton.json", "-o", str(d / "skeleton.json")],
        ["synth", "m.model", "frames_0001.obj", "-o", "frames.obj"],
        ["align", "ex.npz", "-o", "hard.npz"],
        ["skeleton", "suggest", "m.model", "--end-effectors", "0,1", "-o", "m.model"],
        ["export", "m.model", "t.npz", "--ik", "skeleton.json", "-o", "skeleton.json"],
    ]
    (d / "sub").mkdir()
    for args in cases:
        clean_error(*call(*args)[::2], "would overwrite the input")
    (d / "sub").rmdir()
    assert snapshot(d) == before


def test_skeleton_helpers_take_numpy_indices_and_check_labels(files):
    model = Model.load(files / "m.model")
    data = json.loads((files / "skeleton.json").read_text())
    for j in data["joints"]:
        j["control"] = np.int64(j["control"])
    data["end_effectors"] = [np.int64(e) for e in data["end_effectors"]]
    sk = sd.Skeleton.from_dict(data, model)
    assert sk.end_effectors == [int(e) for e in data["end_effectors"]]
    with pytest.raises(InputError, match="labels for"):
        sd.suggest_skeleton(model, [0, 1], labels=["only one"])


def test_register_details_never_overwrite_the_scans(tmp_path, monkeypatch):
    # The detail meshes are written as DIR/<scan name>.ply: into the scans' own folder they
    # would replace the scans with copies moved into the template's frame.
    monkeypatch.chdir(tmp_path)
    for name in ("template.obj", "scan.ply"):
        (tmp_path / name).write_text("# a mesh\n")
    (tmp_path / "markers").mkdir()
    before = snapshot(tmp_path)
    code, _, err = call("register", "template.obj", "scan.ply", "--markers", "markers", "-o", "out.npz",
                        "--details", ".")
    clean_error(code, err, "would overwrite the input", "scan.ply")
    assert snapshot(tmp_path) == before


def test_multi_frame_writes_change_all_frames_or_none(files, tmp_path):
    from sparsedeform.synthesis import save_frames

    v, f = _bar()
    for i in range(5):
        sd.save_mesh(tmp_path / f"out_{i:04d}.obj", v, f)
    before = snapshot(tmp_path)
    (tmp_path / "out_0003.obj").unlink()
    (tmp_path / "out_0003.obj").mkdir()  # a folder in the way of frame 3
    del before["out_0003.obj"]
    with pytest.raises(FormatError, match="out_0003.obj"):
        save_frames(tmp_path / "out.obj", np.stack([v + 1.0] * 5), f)
    assert snapshot(tmp_path) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"out_{i:04d}.obj" for i in range(5)]


# ----------------------------------------------------------------------------- item 8


def test_a_fifo_as_an_input_is_refused_without_blocking(files, tmp_path):
    fifo = tmp_path / "m.model"
    os.mkfifo(fifo)
    t0 = time.perf_counter()
    clean_error(*call("info", fifo)[::2], "not a regular file")
    clean_error(*call("synth", fifo, files / "t.npz", "-o", tmp_path / "o.npz")[::2], "FIFO")
    clean_error(*call("animate", files / "m.model", files / "t.npz", "--ik", fifo, "-o", tmp_path / "o.npz")[::2], "FIFO")
    assert time.perf_counter() - t0 < 30


def test_ctrl_c_during_start_up_interrupts(files):
    p = subprocess.Popen([sys.executable, "-m", "sparsedeform.cli", "info", str(files / "m.model")],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # Wait until the package's own start-up has begun (its extension is mapped), then Ctrl-C.
    maps = Path(f"/proc/{p.pid}/maps")
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and p.poll() is None:
        with contextlib.suppress(OSError):
            if "sparsedeform/_core" in maps.read_text():
                break
        time.sleep(0.002)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    # Interrupted (one line, 130 or killed by SIGINT), or done before the signal came (0).
    assert p.returncode in (130, -signal.SIGINT, 0), (p.returncode, err)
    assert "Traceback" not in err, err
    if p.returncode != 0:
        assert err.strip() == "sparsedeform: interrupted", err


def test_the_api_refuses_complex_and_boolean_arguments(files):
    model = Model.load(files / "m.model")
    c = model.rest[model.controls].astype(complex) + 1j
    with pytest.raises(InputError, match="real numbers"):
        model.synthesize(c)
    with pytest.raises(InputError, match="bones must be a positive integer"):
        Model.fit(sd.load_examples(files / "ex.npz"), bones=True)


def test_alignment_names_the_frame_and_vertex():
    v, _ = _bar()
    frames = np.stack([v, v + 1.0, v * 2.0])
    frames[2, 5, 1] = np.nan
    with pytest.raises(InputError, match=r"frame 2 vertex 5 has a non-finite coordinate"):
        sd.align_frames(frames)
    frames[2, 5, 1] = 0.0
    frames[1] = v * 1e308  # finite, but rotated onto frame 0 it overflows
    frames[1, :, 0] = -frames[1, :, 0]
    with pytest.raises(sd.SparseDeformError, match=r"aligning frame 1 to frame 0"):
        sd.align_frames(frames)


def test_a_byte_order_mark_in_a_csv_is_read(files, tmp_path):
    text = (files / "t.csv").read_bytes()
    (tmp_path / "bom.csv").write_bytes(b"\xef\xbb\xbf" + text)
    a, b = sd.load_track(tmp_path / "bom.csv"), sd.load_track(files / "t.csv")
    np.testing.assert_array_equal(a.positions, b.positions)


# ----------------------------------------------------------------------------- item 7


def _viewer() -> Path | None:
    for candidate in (os.environ.get("SPARSEDEFORM_VIEWER"),
                      os.path.join(os.environ.get("CARGO_TARGET_DIR", "target"), "release", "sparsedeform-viewer")):
        if candidate and os.access(candidate, os.X_OK):
            return Path(candidate)
    return None


def test_the_viewer_and_python_refuse_the_same_files(files, tmp_path):
    viewer = _viewer()
    if viewer is None:
        pytest.skip("the viewer is not built (set SPARSEDEFORM_VIEWER)")
    good = json.loads((files / "skeleton.json").read_text())
    skeletons = {
        "v2.json": {**good, "version": 2},
        "format.json": {**good, "format": "other"},
        "hinge.json": {**good, "joints": [{**good["joints"][0], "type": "hinge"}, *good["joints"][1:]]},
        "labels.json": {**good, "labels": ["a"]},
        "no_ee.json": {**good, "end_effectors": []},
    }
    tracks = {"points.csv": "# fps=30 points=7.5 frames=1\nframe,point,x,y,z\n0,0,1,2,3\n",
              "claim.csv": "# fps=30 points=5 frames=15000000\nframe,point,x,y,z\n0,0,1,2,3\n"}
    for name, data in skeletons.items():
        (tmp_path / name).write_text(json.dumps(data))
        code, _, err = call("animate", files / "m.model", files / "t.npz", "--ik", tmp_path / name,
                            "-o", tmp_path / "a.npz")
        v = subprocess.run([str(viewer), str(files / "m.model"), "--ik", str(tmp_path / name), "--screenshot",
                            str(tmp_path / "s.png")], capture_output=True, text=True, timeout=60)
        assert code == 1 and v.returncode != 0 and name in v.stderr, (name, err, v.stderr)
    for name, text in tracks.items():
        (tmp_path / name).write_text(text)
        code, _, err = call("info", tmp_path / name)
        v = subprocess.run([str(viewer), str(files / "m.model"), str(tmp_path / name), "--screenshot",
                            str(tmp_path / "s.png")], capture_output=True, text=True, timeout=60)
        assert code == 1 and v.returncode != 0 and name in v.stderr, (name, err, v.stderr)
        # The same core message on both sides.
        assert err.split(f"{name}: ", 1)[1].strip() in v.stderr, (err, v.stderr)
    assert not (tmp_path / "s.png").exists()
