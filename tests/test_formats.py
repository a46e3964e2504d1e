"""Tests of sparsedeform.formats: round trips, rejections and safe writing."""

from __future__ import annotations

import dataclasses
import math
import os
import zipfile
from pathlib import Path

import numpy as np
import pytest
import trimesh

from sparsedeform import formats
from sparsedeform.errors import FormatError, InputError
from sparsedeform.formats import ExampleSet, Track

SHARED_DATA = Path("/work/shared/data")
# (file, frames, vertices, triangles) from the shared data's README.
SHARED_SETS = [
    ("horse-poses.npz", 10, 8431, 16843),
    ("face-poses.npz", 9, 29299, 57836),
    ("horse-gallop.npz", 48, 8431, 16843),
    ("samba.npz", 175, 9971, 19938),
]


# --------------------------------------------------------------------------------------------
# Fixtures


@pytest.fixture
def sphere() -> tuple[np.ndarray, np.ndarray]:
    """A small icosphere with coordinates that need all 17 digits."""
    mesh = trimesh.creation.icosphere(subdivisions=1)
    rng = np.random.default_rng(0)
    return mesh.vertices + rng.normal(scale=1e-3, size=mesh.vertices.shape), mesh.faces.astype(np.int64)


@pytest.fixture
def poses(sphere) -> ExampleSet:
    vertices, faces = sphere
    rng = np.random.default_rng(1)
    frames = vertices[None] + rng.normal(scale=0.05, size=(4, *vertices.shape))
    return ExampleSet(
        frames, faces, controls=np.array([3, 0, 17]), labels=["nose", "", "tail"],
        names=[f"p{i}" for i in range(4)],
    )


TET_VERTICES = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
TET_FACES = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])


def write_npz(path: Path, **arrays) -> Path:
    np.savez(path, **arrays)
    return path


def write_text(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


def files_in(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def assert_same_examples(a: ExampleSet, b: ExampleSet) -> None:
    assert a.vertices.tobytes() == b.vertices.tobytes()
    np.testing.assert_array_equal(a.faces, b.faces)
    assert a.names == b.names
    assert a.labels == b.labels
    if a.controls is None:
        assert b.controls is None
    else:
        np.testing.assert_array_equal(a.controls, b.controls)


# --------------------------------------------------------------------------------------------
# Example sets: round trips


@pytest.mark.parametrize("with_controls", [True, False])
def test_npz_examples_round_trip(tmp_path, poses, with_controls):
    if not with_controls:
        poses = ExampleSet(poses.vertices, poses.faces, names=poses.names)
    formats.save_examples(tmp_path / "set.npz", poses)
    loaded = formats.load_examples(tmp_path / "set.npz")
    assert_same_examples(poses, loaded)
    assert loaded.vertices.dtype == np.float64 and loaded.faces.dtype == np.int64
    assert loaded.source == str(tmp_path / "set.npz")
    with np.load(tmp_path / "set.npz") as raw:
        assert raw["vertices"].dtype == np.float64
        assert raw["faces"].dtype == np.int32
    assert files_in(tmp_path) == ["set.npz"]


def test_npz_single_frame_and_default_names(tmp_path):
    path = write_npz(tmp_path / "one.npz", vertices=TET_VERTICES.astype(np.float32), faces=TET_FACES)
    loaded = formats.load_examples(path)
    assert (loaded.n_frames, loaded.n_vertices, loaded.n_faces) == (1, 4, 4)
    assert loaded.names == ["frame0"]
    assert loaded.controls is None and loaded.labels is None


@pytest.mark.parametrize("extensions", [[".obj"], [".ply"], [".obj", ".PLY", ".OBJ"]])
def test_mesh_folder_natural_order(tmp_path, poses, extensions):
    stems = ["pose10", "pose2", "pose1", "Pose3"]  # expected order: 1, 2, Pose3, 10
    for i, stem in enumerate(stems):
        formats.save_mesh(tmp_path / (stem + extensions[i % len(extensions)]), poses.vertices[i], poses.faces)
    write_text(tmp_path / "notes.txt", "not a mesh")
    loaded = formats.load_examples(tmp_path)
    assert [Path(n).stem for n in loaded.names] == ["pose1", "pose2", "Pose3", "pose10"]
    order = [stems.index(Path(n).stem) for n in loaded.names]
    assert loaded.vertices.tobytes() == poses.vertices[order].tobytes()
    np.testing.assert_array_equal(loaded.faces, poses.faces)
    assert loaded.source == str(tmp_path)


@pytest.mark.parametrize("ext", [".obj", ".ply"])
def test_single_mesh_file_is_one_frame(tmp_path, sphere, ext):
    vertices, faces = sphere
    formats.save_mesh(tmp_path / f"m{ext}", vertices, faces)
    loaded = formats.load_examples(tmp_path / f"m{ext}")
    assert loaded.n_frames == 1 and loaded.names == [f"m{ext}"]
    assert loaded.vertices[0].tobytes() == vertices.tobytes()


def test_obj_keeps_vertex_order_with_uvs_normals_and_unused_vertices(tmp_path):
    # trimesh, left to its defaults, drops vertex 3 and splits vertices along UV seams.
    path = write_text(tmp_path / "uv.obj", """
v 0 0 0
v 1 0 0
v 0 1 0
v 5 5 5
v 0 0 1
vt 0 0
vt 1 0
vt 0 1
vn 0 0 1
f 5/1/1 1/2/1 2/3/1
f 1/3/1 5/2/1 3/1/1
f 2/1 3/2 5/3
""")
    loaded = formats.load_examples(path)
    np.testing.assert_array_equal(loaded.vertices[0], [[0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 5, 5], [0, 0, 1]])
    np.testing.assert_array_equal(loaded.faces, [[4, 0, 1], [0, 4, 2], [1, 2, 4]])


@pytest.mark.parametrize("ext", [".obj", ".ply"])
def test_polygons_are_triangulated_consistently(tmp_path, ext):
    vertices = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0.5, 0.5, 1], [0.5, 2, 0]])
    polygons = [[0, 1, 2, 3], [0, 1, 4], [3, 2, 5, 4, 0]]
    for i in range(2):
        write_polygon_mesh(tmp_path / f"f{i}{ext}", vertices + i, polygons)
    loaded = formats.load_examples(tmp_path)
    assert loaded.n_frames == 2
    # Fans around each polygon's first corner (trimesh orders triangles, quads, larger).
    fans = [(0, 1, 4), (0, 1, 2), (0, 2, 3), (2, 3, 5), (3, 4, 5), (0, 3, 4)]
    assert sorted(tuple(sorted(f)) for f in loaded.faces.tolist()) == sorted(fans)


def write_polygon_mesh(path: Path, vertices: np.ndarray, polygons: list[list[int]]) -> Path:
    if path.suffix == ".obj":
        text = "".join(f"v {x!r} {y!r} {z!r}\n" for x, y, z in vertices.tolist())
        text += "".join("f " + " ".join(str(i + 1) for i in p) + "\n" for p in polygons)
    else:
        text = (
            f"ply\nformat ascii 1.0\nelement vertex {len(vertices)}\nproperty double x\n"
            f"property double y\nproperty double z\nelement face {len(polygons)}\n"
            "property list uchar int vertex_indices\nend_header\n"
        )
        text += "".join(f"{x!r} {y!r} {z!r}\n" for x, y, z in vertices.tolist())
        text += "".join(f"{len(p)} " + " ".join(map(str, p)) + "\n" for p in polygons)
    return write_text(path, text)


# --------------------------------------------------------------------------------------------
# Example sets: shared real data


@pytest.mark.parametrize(("name", "frames", "vertices", "triangles"), SHARED_SETS)
def test_shared_data_loads(name, frames, vertices, triangles):
    path = SHARED_DATA / name
    if not path.is_file():
        pytest.skip(f"{path} is not available")
    loaded = formats.load_examples(path)
    assert (loaded.n_frames, loaded.n_vertices, loaded.n_faces) == (frames, vertices, triangles)
    assert len(loaded.names) == frames and loaded.controls is not None
    with np.load(path) as raw:
        np.testing.assert_array_equal(loaded.vertices, raw["vertices"])
        np.testing.assert_array_equal(loaded.controls, raw["controls"])
    indices, labels = formats.load_controls(path, loaded.n_vertices)
    np.testing.assert_array_equal(indices, loaded.controls)
    assert labels is None


def test_shared_data_round_trip(tmp_path):
    path = SHARED_DATA / "horse-poses.npz"
    if not path.is_file():
        pytest.skip(f"{path} is not available")
    loaded = formats.load_examples(path)
    formats.save_examples(tmp_path / "copy.npz", loaded)
    assert_same_examples(loaded, formats.load_examples(tmp_path / "copy.npz"))


# --------------------------------------------------------------------------------------------
# Example sets: rejections


def _npz(**overrides):
    """Build an .npz in tmp_path from the tetrahedron, with some arrays replaced or removed."""

    def make(tmp_path: Path) -> Path:
        arrays = {"vertices": np.stack([TET_VERTICES, TET_VERTICES + 1]), "faces": TET_FACES}
        arrays.update(overrides)
        return write_npz(tmp_path / "bad.npz", **{k: v for k, v in arrays.items() if v is not None})

    return make


def _nan_at(frame: int, vertex: int, value: float = np.nan) -> np.ndarray:
    vertices = np.stack([TET_VERTICES, TET_VERTICES + 1])
    vertices[frame, vertex, 1] = value
    return vertices


def _file(name: str, content: str | bytes):
    def make(tmp_path: Path) -> Path:
        path = tmp_path / name
        if isinstance(content, bytes):
            path.write_bytes(content)
        else:
            path.write_text(content)
        return path

    return make


def _ply_ascii(vertex_count: int, face_count: int, body: str) -> str:
    return (
        f"ply\nformat ascii 1.0\nelement vertex {vertex_count}\nproperty float x\nproperty float y\n"
        f"property float z\nelement face {face_count}\nproperty list uchar int vertex_indices\n"
        f"end_header\n{body}"
    )


TRIANGLE_OBJ = "v 0 0 0\nv 1 0 0\nv 0 1 0\n"
TRIANGLE_PLY_VERTICES = "0 0 0\n1 0 0\n0 1 0\n"


def _empty_folder(tmp_path: Path) -> Path:
    (tmp_path / "empty").mkdir()
    write_text(tmp_path / "empty" / "readme.txt", "no meshes here")
    return tmp_path / "empty"


def _pickled_names(tmp_path: Path) -> Path:
    path = tmp_path / "pickled.npz"
    names = np.array(["a", 1], dtype=object)
    np.savez(path, vertices=TET_VERTICES, faces=TET_FACES, names=names, allow_pickle=True)
    return path


@pytest.mark.parametrize(
    ("make", "error", "message"),
    [
        (lambda t: t / "nowhere.npz", FormatError, r"nowhere\.npz: no such file or folder"),
        (_empty_folder, FormatError, r"empty: folder holds no \.obj or \.ply meshes"),
        (_file("mesh.stl", "solid"), FormatError, r"unknown extension '\.stl'"),
        (_file("junk.npz", b"\x00\x01 not a zip"), FormatError, r"junk\.npz: not an \.npz archive"),
        (_pickled_names, FormatError, r"cannot read array 'names'.*allow_pickle"),
        (_npz(faces=None), FormatError, r"missing array\(s\) 'faces' \(found 'vertices'\)"),
        (_npz(vertices=None), FormatError, r"missing array\(s\) 'vertices'"),
        (_npz(vertices=np.zeros((2, 4, 2))), InputError, r"vertices must have shape F × V × 3, got \(2, 4, 2\)"),
        (_npz(vertices=np.zeros((1, 2, 4, 3))), InputError, r"vertices must have shape F × V × 3 or V × 3, got \(1, 2, 4, 3\)"),
        (_npz(vertices=np.full((4, 3), "a")), InputError, r"vertices must be numeric, got dtype <U1"),
        (_npz(vertices=np.zeros((2, 0, 3))), InputError, r"the mesh has no vertices"),
        (_npz(vertices=np.zeros((0, 4, 3))), InputError, r"the example set has no frames"),
        (_npz(vertices=_nan_at(1, 2)), InputError, r"frame 1 \(frame1\) vertex 2 has a non-finite coordinate \(1\.0, nan, 1\.0\)"),
        (_npz(vertices=_nan_at(0, 3, np.inf)), InputError, r"frame 0 \(frame0\) vertex 3 has a non-finite coordinate"),
        (_npz(faces=TET_FACES.astype(float)), InputError, r"faces must be integer vertex indices, got dtype float64"),
        (_npz(faces=TET_FACES[:, :2]), InputError, r"faces must have shape T × 3 \(triangles\), got \(4, 2\)"),
        (_npz(faces=np.zeros((0, 3), int)), InputError, r"the mesh has no faces"),
        (_npz(faces=np.array([[0, 1, 2], [0, 1, 4]])), InputError, r"face 1 \[0, 1, 4\] refers to vertex 4, but the mesh has 4 vertices \(valid 0\.\.3\)"),
        (_npz(faces=np.array([[0, 1, 2], [0, -1, 3]])), InputError, r"face 1 \[0, -1, 3\] has a negative vertex index"),
        (_npz(faces=np.array([[0, 1, 2], [3, 1, 3], [2, 2, 2]])), InputError, r"face 1 \[3, 1, 3\] is degenerate \(repeats a vertex\) \(2 in all\)"),
        (_npz(names=np.array(["a"])), InputError, r"1 names for 2 frames"),
        (_npz(names=np.array([1, 2])), InputError, r"names must be a 1-D array of strings, got dtype int64"),
        (_npz(labels=np.array(["a"])), InputError, r"labels are given but there are no controls"),
        (_npz(controls=np.array([0, 1]), labels=np.array(["a"])), InputError, r"1 labels for 2 control points"),
        (_npz(controls=np.array([0, 4])), InputError, r"control point 1 is vertex 4, out of range for a mesh of 4 vertices"),
        (_npz(controls=np.array([2, 0, 2])), InputError, r"control points 0 and 2 are both vertex 2"),
        (_npz(controls=np.array([], int)), InputError, r"the list of control points is empty"),
        (_npz(controls=np.array([0.0, 1.0])), InputError, r"controls must be integer vertex indices, got dtype float64"),
        (_file("garbage.obj", "this is not an obj\n"), InputError, r"garbage\.obj: the mesh has no vertices"),
        (_file("points.obj", TRIANGLE_OBJ), InputError, r"points\.obj: the mesh has no faces"),
        (_file("bad_float.obj", "v 0 0 0\nv 1 abc 0\nv 0 1 0\nf 1 2 3\n"), FormatError, r"bad_float\.obj: cannot parse \.obj mesh"),
        (_file("nan.obj", "v 0 0 0\nv 1 nan 0\nv 0 1 0\nf 1 2 3\n"), InputError, r"frame 0 \(nan\.obj\) vertex 1 has a non-finite coordinate"),
        (_file("segment.obj", TRIANGLE_OBJ + "f 1 2 3\nf 1 2\n"), InputError, r"segment\.obj line 5: a face with 2 vertices cannot be triangulated"),
        (_file("range.obj", TRIANGLE_OBJ + "f 1 2 3\nf 1 2 7\nf 1 2 7\n"), InputError, r"range\.obj line 5: face refers to vertex 7, but the file has 3 vertices"),
        (_file("zero.obj", TRIANGLE_OBJ + "f 0 1 2\n"), InputError, r"zero\.obj line 4: face refers to vertex 0.*OBJ indices start at 1"),
        (_file("relative.obj", TRIANGLE_OBJ + "f -1 -2 -4\n"), InputError, r"relative\.obj line 4: face refers to vertex -4, but only 3 vertices precede it"),
        (_file("token.obj", TRIANGLE_OBJ + "f 1 2 x\n"), FormatError, r"token\.obj line 4: face vertex 'x' is not an integer index"),
        (_file("degenerate.obj", TRIANGLE_OBJ + "f 1 2 2\n"), InputError, r"face 0 \[0, 1, 1\] is degenerate"),
        (_file("segment.ply", _ply_ascii(3, 2, TRIANGLE_PLY_VERTICES + "3 0 1 2\n2 0 1\n")), InputError, r"segment\.ply: face 1 has 2 vertices and cannot be triangulated"),
        (_file("short.ply", _ply_ascii(3, 1, "0 0 0\n1 0 0\n")), FormatError, r"short\.ply: the header declares 3 vertices but 2 were read \(truncated file\?\)"),
        # trimesh loses vertices here; the file must be refused rather than read wrongly.
        (_file("uvrel.obj", TRIANGLE_OBJ + "v 5 5 5\nvt 0 0\nvt 1 0\nvt 0 1\nf 1/1 2/2 3/3\nf 2/1 3/2 -1/3\n"),
         FormatError, r"uvrel\.obj: the file has 4 vertices but trimesh read 3; it cannot be read without renumbering"),
        (_file("relative_ok.obj", TRIANGLE_OBJ + "v 5 5 5\nf -4 -3 -2\nf 1 1 1\n"), InputError, r"face 1 \[0, 0, 0\] is degenerate"),
        (_file("fewfaces.ply", _ply_ascii(3, 2, TRIANGLE_PLY_VERTICES + "3 0 1 2\n")), FormatError, r"fewfaces\.ply: the header declares 2 faces but 1 were read"),
        (_file("range.ply", _ply_ascii(3, 1, TRIANGLE_PLY_VERTICES + "3 0 1 5\n")), InputError, r"face 0 \[0, 1, 5\] refers to vertex 5, but the mesh has 3 vertices"),
        (_file("noface.ply", _ply_ascii(3, 0, TRIANGLE_PLY_VERTICES)), InputError, r"noface\.ply: the mesh has no faces"),
        (_file("magic.ply", "not a ply\n"), FormatError, r"magic\.ply: not a PLY file"),
        (_file("header.ply", "ply\nformat ascii 1.0\nelement vertex 3\n"), FormatError, r"header\.ply: PLY header has no 'end_header' line"),
        (_file("binary.ply", b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\n"
                             b"property float y\nproperty float z\nelement face 1\n"
                             b"property list uchar int vertex_indices\nend_header\n" + bytes(20)),
         FormatError, r"binary\.ply: cannot parse \.ply mesh"),
    ],
)
def test_load_examples_rejects(tmp_path, make, error, message):
    path = make(tmp_path)
    with pytest.raises(error, match=message):
        formats.load_examples(path)


def _binary_ply(vertices: np.ndarray, polygons: list[list[int]]) -> bytes:
    header = (
        f"ply\nformat binary_little_endian 1.0\nelement vertex {len(vertices)}\nproperty float x\n"
        f"property float y\nproperty float z\nelement face {len(polygons)}\n"
        "property list uchar int vertex_indices\nend_header\n"
    ).encode()
    body = np.asarray(vertices, "<f4").tobytes()
    for polygon in polygons:
        body += bytes([len(polygon)]) + np.asarray(polygon, "<i4").tobytes()
    return header + body


@pytest.mark.parametrize(
    ("polygons", "error", "message"),
    [
        ([[0, 1, 2, 3], [0, 1, 3]], FormatError, r"b\.ply: cannot parse \.ply mesh .*faces of mixed sizes"),
        ([[0, 1], [1, 2]], InputError, r"b\.ply: face 0 has 2 vertices and cannot be triangulated \(3 or more needed\) \(2 in all\)"),
    ],
)
def test_binary_ply_rejects(tmp_path, polygons, error, message):
    (tmp_path / "b.ply").write_bytes(_binary_ply(TET_VERTICES, polygons))
    with pytest.raises(error, match=message):
        formats.load_examples(tmp_path / "b.ply")


def test_binary_ply_quads_load(tmp_path):
    (tmp_path / "q.ply").write_bytes(_binary_ply(TET_VERTICES, [[0, 1, 2, 3]]))
    vertices, faces = formats.load_mesh(tmp_path / "q.ply")
    np.testing.assert_array_equal(vertices, TET_VERTICES)
    np.testing.assert_array_equal(faces, [[0, 1, 2], [2, 3, 0]])


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ("vertices", r"pose2\.obj: 13 vertices, but pose1\.obj has 12"),
        ("face count", r"pose2\.obj: 19 triangles, but pose1\.obj has 20"),
        ("face", r"pose2\.obj: face 5 is \[\d+, \d+, \d+\], but in pose1\.obj it is \[\d+, \d+, \d+\]"),
    ],
)
def test_mesh_folder_rejects_other_topology(tmp_path, change, message):
    mesh = trimesh.creation.icosahedron()
    vertices, faces = mesh.vertices, mesh.faces
    formats.save_mesh(tmp_path / "pose1.obj", vertices, faces)
    if change == "vertices":
        vertices = np.vstack([vertices, [[9.0, 9, 9]]])
    elif change == "face count":
        faces = faces[:-1]
    else:
        faces = faces.copy()
        faces[5] = faces[5, ::-1]
    formats.save_mesh(tmp_path / "pose2.obj", vertices, faces)
    with pytest.raises(InputError, match=message):
        formats.load_examples(tmp_path)


def test_example_set_validates_direct_construction():
    with pytest.raises(InputError, match=r"<memory>: face 0 \[0, 1, 9\] refers to vertex 9"):
        ExampleSet(TET_VERTICES[None], [[0, 1, 9]])
    with pytest.raises(InputError, match=r"vertices is not a rectangular array"):
        ExampleSet([[[0, 0, 0]], [[0, 0]]], TET_FACES)
    example = ExampleSet(TET_VERTICES[None].astype(np.float32), TET_FACES.astype(np.int32), controls=[1, 2])
    assert example.vertices.dtype == np.float64 and example.faces.dtype == np.int64
    assert example.controls.dtype == np.int64 and example.names == ["frame0"]
    with pytest.raises(dataclasses.FrozenInstanceError):
        example.source = "elsewhere"  # type: ignore[misc]


def test_save_examples_rejects(tmp_path, poses):
    with pytest.raises(FormatError, match=r"example sets are saved as \.npz, got '\.obj'"):
        formats.save_examples(tmp_path / "set.obj", poses)
    with pytest.raises(InputError, match=r"expected an ExampleSet, got dict"):
        formats.save_examples(tmp_path / "set.npz", {"vertices": poses.vertices})  # type: ignore[arg-type]
    assert files_in(tmp_path) == []


# --------------------------------------------------------------------------------------------
# Control points


@pytest.mark.parametrize(
    "labels",
    [None, ["left_hand", "right_foot", "nose"], ["a", "", "ü-tail"]],
)
def test_controls_text_round_trip(tmp_path, labels):
    indices = np.array([42, 0, 7])
    formats.save_controls(tmp_path / "controls.txt", indices, labels)
    loaded, loaded_labels = formats.load_controls(tmp_path / "controls.txt", 43)
    np.testing.assert_array_equal(loaded, indices)
    assert loaded.dtype == np.int64
    assert loaded_labels == labels


def test_controls_text_comments_blank_lines_and_missing_labels(tmp_path):
    path = write_text(tmp_path / "c.txt", "# header comment\n\n  12   head  # trailing comment\n3\n\t+5 tail\n# 99\n")
    indices, labels = formats.load_controls(path, 13)
    np.testing.assert_array_equal(indices, [12, 3, 5])
    assert labels == ["head", "", "tail"]


def test_controls_from_npz_and_example_set(tmp_path, poses):
    formats.save_examples(tmp_path / "set.npz", poses)
    for source in (tmp_path / "set.npz", poses):
        indices, labels = formats.load_controls(source, poses.n_vertices)
        np.testing.assert_array_equal(indices, poses.controls)
        assert labels == poses.labels
    write_npz(tmp_path / "bare.npz", controls=np.array([1, 2], dtype=np.int32))
    indices, labels = formats.load_controls(tmp_path / "bare.npz", 3)
    assert indices.tolist() == [1, 2] and labels is None


@pytest.mark.parametrize(
    ("text", "n_vertices", "error", "message"),
    [
        ("1\n2\nabc\n", 10, FormatError, r"c\.txt line 3: 'abc' is not an integer vertex index"),
        ("1\n\n3.5 x\n", 10, FormatError, r"line 3: '3\.5' is not an integer vertex index"),
        ("1 a b\n", 10, FormatError, r"line 1: expected '<vertex index> \[label\]', got 3 fields"),
        ("# ok\n-2\n", 10, InputError, r"line 2: vertex index -2 is negative"),
        ("4\n10\n", 10, InputError, r"line 2: vertex index 10 is out of range for a mesh of 10 vertices \(valid 0\.\.9\)"),
        ("4\n5\n# 4\n\n4 again\n", 10, InputError, r"vertex 4 is listed twice \(lines 1 and 5\)"),
        ("# nothing\n\n", 10, InputError, r"c\.txt: the file lists no control points"),
    ],
)
def test_load_controls_rejects_text(tmp_path, text, n_vertices, error, message):
    with pytest.raises(error, match=message):
        formats.load_controls(write_text(tmp_path / "c.txt", text), n_vertices)


def test_load_controls_rejects_other_sources(tmp_path):
    with pytest.raises(FormatError, match=r"missing\.txt: no such file"):
        formats.load_controls(tmp_path / "missing.txt", 10)
    write_npz(tmp_path / "v.npz", vertices=TET_VERTICES)
    with pytest.raises(FormatError, match=r"missing array\(s\) 'controls'"):
        formats.load_controls(tmp_path / "v.npz", 10)
    write_npz(tmp_path / "c2.npz", controls=np.array([[1, 2]]))
    with pytest.raises(InputError, match=r"controls must be a 1-D array of indices, got shape \(1, 2\)"):
        formats.load_controls(tmp_path / "c2.npz", 10)
    with pytest.raises(InputError, match=r"the example set has no control points"):
        formats.load_controls(ExampleSet(TET_VERTICES[None], TET_FACES), 4)
    with pytest.raises(InputError, match=r"n_vertices must be a positive integer, got 0"):
        formats.load_controls(tmp_path / "c2.npz", 0)


@pytest.mark.parametrize(
    ("indices", "labels", "error", "message"),
    [
        ([1, -3], None, InputError, r"control point 1 is vertex -3, out of range"),
        ([1, 2, 1], None, InputError, r"control points 0 and 2 are both vertex 1"),
        ([], None, InputError, r"the list of control points is empty"),
        ([1, 2], ["a"], InputError, r"1 labels for 2 control points"),
        ([1, 2], ["a", "left hand"], InputError, r"label 1 'left hand' contains whitespace or '#'"),
        ([1, 2], ["a#b", "c"], InputError, r"label 0 'a#b' contains whitespace or '#'"),
        ([1, 2], ["a", 3], InputError, r"labels entry 1 is int, not a string"),
    ],
)
def test_save_controls_rejects(tmp_path, indices, labels, error, message):
    with pytest.raises(error, match=message):
        formats.save_controls(tmp_path / "c.txt", indices, labels)
    assert files_in(tmp_path) == []


def test_save_controls_refuses_npz(tmp_path):
    with pytest.raises(FormatError, match=r"save_controls writes text"):
        formats.save_controls(tmp_path / "c.npz", [1, 2])


# --------------------------------------------------------------------------------------------
# Tracks


@pytest.fixture
def track() -> Track:
    rng = np.random.default_rng(2)
    positions = rng.normal(size=(6, 4, 3))
    positions[0, 0] = [0.1 + 0.2, -0.0, 1e-300]  # values whose decimal form is delicate
    positions[1, 2] = [5e-324, 1.7976931348623157e308, -2.5]
    visible = rng.random((6, 4)) > 0.3
    visible[0, 0] = visible[1, 2] = True
    visible[3, 1] = False
    positions[3, 1] = np.nan
    visible[4, 3] = False
    positions[4, 3] = [1.0, 2.0, np.inf]  # invisible points may hold anything
    return Track(positions, visible, fps=29.97, labels=["hand, left", 'say "hi"', "ü", ""])


def test_track_npz_round_trip_keeps_everything(tmp_path, track):
    formats.save_track(tmp_path / "t.npz", track)
    loaded = formats.load_track(tmp_path / "t.npz")
    assert loaded.positions.tobytes() == track.positions.tobytes()
    np.testing.assert_array_equal(loaded.visible, track.visible)
    assert loaded.fps == track.fps and loaded.labels == track.labels
    assert files_in(tmp_path) == ["t.npz"]


@pytest.mark.parametrize("labels", [True, False])
def test_track_csv_round_trip_is_bit_exact(tmp_path, track, labels):
    if not labels:
        track = Track(track.positions, track.visible, track.fps)
    formats.save_track(tmp_path / "t.csv", track)
    loaded = formats.load_track(tmp_path / "t.csv")
    np.testing.assert_array_equal(loaded.visible, track.visible)
    visible = track.visible
    assert loaded.positions[visible].tobytes() == track.positions[visible].tobytes()
    assert np.isnan(loaded.positions[~visible]).all()
    assert loaded.fps == track.fps and loaded.labels == track.labels
    lines = (tmp_path / "t.csv").read_text(encoding="utf-8").splitlines()
    assert "# fps=29.97 points=4 frames=6" in lines and "frame,point,x,y,z" in lines
    assert len([line for line in lines if not line.startswith("#")]) == 1 + visible.sum()


def test_track_csv_accepts_extra_columns_and_reordering(tmp_path):
    path = write_text(tmp_path / "t.csv", '# fps=30 points=2 frames=1\npoint,label,frame,z,y,x\n1,"a,b",0,3,2,1\n')
    loaded = formats.load_track(path)
    np.testing.assert_array_equal(loaded.positions[0, 1], [1, 2, 3])
    assert loaded.visible.tolist() == [[False, True]] and loaded.fps == 30.0


def test_track_accepts_integer_visibility():
    track = Track(np.zeros((1, 2, 3)), np.array([[1, 0]], dtype=np.uint8), fps=np.float32(24))
    assert track.visible.dtype == bool and track.fps == 24.0 and type(track.fps) is float
    assert (track.n_frames, track.n_points) == (1, 2)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"positions": np.zeros((2, 3, 2))}, r"positions must have shape F × K × 3, got \(2, 3, 2\)"),
        ({"positions": np.zeros((0, 3, 3)), "visible": np.zeros((0, 3), bool)}, r"hold no frames or no points"),
        ({"visible": np.ones((2, 4), bool)}, r"visible has shape \(2, 4\), but positions have 2 frames × 3 points"),
        ({"visible": np.full((2, 3), 2)}, r"visible must be boolean, got dtype int64"),
        ({"fps": 0}, r"fps must be a finite number > 0, got 0"),
        ({"fps": -24.0}, r"fps must be a finite number > 0, got -24\.0"),
        ({"fps": math.nan}, r"fps must be a finite number > 0, got nan"),
        ({"fps": math.inf}, r"fps must be a finite number > 0, got inf"),
        ({"fps": True}, r"fps must be a finite number > 0, got True"),
        ({"fps": "30"}, r"fps must be a finite number > 0, got '30'"),
        ({"labels": ["a", "b"]}, r"2 labels for 3 points"),
        ({"positions": np.where(np.arange(3)[None, :, None] == 1, np.nan, np.zeros((2, 3, 3)))},
         r"frame 0 point 1 is visible but its position \(nan, nan, nan\) is not finite \(2 in all\)"),
    ],
)
def test_track_validation(kwargs, message):
    arguments = {"positions": np.zeros((2, 3, 3)), "visible": np.ones((2, 3), bool), "fps": 30.0}
    arguments.update(kwargs)
    with pytest.raises(InputError, match=message):
        Track(**arguments)


CSV_HEAD = "# fps=30 points=2 frames=3\nframe,point,x,y,z\n"


@pytest.mark.parametrize(
    ("text", "error", "message"),
    [
        ("# fps=30 points=2 frames=3\nframe,point,x,y\n0,0,1,2\n", FormatError, r"line 2: header 'frame,point,x,y' lacks column\(s\) z"),
        ("# fps=30 points=2 frames=3\nframe,point,x,x,y,z\n", FormatError, r"line 2: column 'x' appears twice"),
        ("# points=2 frames=3\nframe,point,x,y,z\n", FormatError, r"no '# fps=\.\.\. points=\.\.\. frames=\.\.\.' comment line"),
        ("# fps=30 points=2\nframe,point,x,y,z\n", FormatError, r"\(frames missing\)"),
        ("# fps=30 points=2 frames=3\n# fps=25\nframe,point,x,y,z\n", FormatError, r"line 2: fps is given again \(first on line 1\)"),
        ("# fps=fast points=2 frames=3\nframe,point,x,y,z\n", FormatError, r"line 1: fps 'fast' is not a number"),
        ("# fps=30 points=2.5 frames=3\nframe,point,x,y,z\n", FormatError, r"line 1: points '2\.5' is not an integer"),
        ("# fps=0 points=2 frames=3\nframe,point,x,y,z\n", InputError, r"fps must be a finite number > 0, got 0\.0"),
        ("# fps=30 points=2 frames=3\n", FormatError, r"no header line 'frame,point,x,y,z'"),
        (CSV_HEAD + "0,0,1,2,3\n1,1,1,2,oops\n", FormatError, r"line 4: z 'oops' is not a number"),
        (CSV_HEAD + "0,0,1,2,3\n1.0,1,1,2,3\n", FormatError, r"line 4: frame '1\.0' is not an integer"),
        (CSV_HEAD + "0,0,1,2\n", FormatError, r"line 3: expected 5 fields like the header, got 4"),
        (CSV_HEAD + "0,2,1,2,3\n", InputError, r"line 3: point 2 out of range \(valid 0\.\.1\)"),
        (CSV_HEAD + "0,-1,1,2,3\n", InputError, r"line 3: point -1 out of range"),
        (CSV_HEAD + "3,0,1,2,3\n", InputError, r"line 3: frame 3 out of range \(valid 0\.\.2\)"),
        (CSV_HEAD + "0,1,1,2,3\n\n2,0,1,2,3\n0,1,4,5,6\n", InputError, r"line 6: frame 0 point 1 was already given on line 3"),
        (CSV_HEAD + "0,1,1,nan,3\n", InputError, r"line 3: frame 0 point 1 has non-finite coordinates"),
        ("# fps=30 points=2 frames=3\n# labels=[\"a\"]\nframe,point,x,y,z\n", InputError, r"line 2: 1 labels for 2 points"),
        ("# fps=30 points=2 frames=3\n# labels=[a, b]\nframe,point,x,y,z\n", FormatError, r"line 2: labels are not a JSON list"),
    ],
)
def test_load_track_csv_rejects(tmp_path, text, error, message):
    with pytest.raises(error, match=message):
        formats.load_track(write_text(tmp_path / "t.csv", text))


def test_load_track_npz_rejects(tmp_path):
    good = {"tracks": np.zeros((2, 3, 3)), "visible": np.ones((2, 3), bool), "fps": np.float64(30)}
    write_npz(tmp_path / "a.npz", tracks=good["tracks"], visible=good["visible"])
    with pytest.raises(FormatError, match=r"a\.npz: missing array\(s\) 'fps'"):
        formats.load_track(tmp_path / "a.npz")
    write_npz(tmp_path / "b.npz", **{**good, "fps": np.array([30.0, 25.0])})
    with pytest.raises(InputError, match=r"b\.npz: fps must be a single number, got shape \(2,\)"):
        formats.load_track(tmp_path / "b.npz")
    write_npz(tmp_path / "c.npz", **{**good, "visible": np.ones((3, 3), bool)})
    with pytest.raises(InputError, match=r"c\.npz: visible has shape \(3, 3\)"):
        formats.load_track(tmp_path / "c.npz")
    with pytest.raises(FormatError, match=r"unknown track extension '\.json'"):
        formats.load_track(tmp_path / "t.json")
    with pytest.raises(FormatError, match=r"missing\.csv: no such file"):
        formats.load_track(tmp_path / "missing.csv")
    with pytest.raises(FormatError, match=r"unknown track extension '\.txt'"):
        formats.save_track(tmp_path / "t.txt", Track(**{"positions": good["tracks"], "visible": good["visible"], "fps": 30}))


# --------------------------------------------------------------------------------------------
# Meshes out


@pytest.mark.parametrize("ext", [".obj", ".ply", ".OBJ"])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_mesh_round_trip_is_exact(tmp_path, sphere, ext, dtype):
    vertices, faces = sphere
    vertices = vertices.astype(dtype)
    formats.save_mesh(tmp_path / f"m{ext}", vertices, faces)
    loaded_vertices, loaded_faces = formats.load_mesh(tmp_path / f"m{ext}")
    assert loaded_vertices.dtype == np.float64 and loaded_faces.dtype == np.int64
    # float32 is written with float32's round-trip precision, so it is exact in float32.
    assert loaded_vertices.astype(dtype).tobytes() == vertices.tobytes()
    np.testing.assert_array_equal(loaded_faces, faces)
    assert files_in(tmp_path) == [f"m{ext}"]


def test_ply_is_binary_little_endian_in_the_given_precision(tmp_path, sphere):
    vertices, faces = sphere
    formats.save_mesh(tmp_path / "d.ply", vertices, faces)
    formats.save_mesh(tmp_path / "f.ply", vertices.astype(np.float32), faces)
    for name, scalar in [("d.ply", b"property double x"), ("f.ply", b"property float x")]:
        head = (tmp_path / name).read_bytes()[:300]
        assert b"format binary_little_endian 1.0" in head and scalar in head


def test_mesh_sequence_round_trip(tmp_path, poses):
    high = np.arange(12.0).reshape(2, 2, 3)
    formats.save_mesh_sequence(tmp_path / "seq.npz", poses.vertices, poses.faces, vertices_high=high, fps=np.float64(24))
    with np.load(tmp_path / "seq.npz") as raw:
        assert sorted(raw.files) == ["faces", "fps", "vertices", "vertices_high"]
        assert raw["vertices"].tobytes() == poses.vertices.tobytes()
        assert raw["faces"].dtype == np.int32
        np.testing.assert_array_equal(raw["vertices_high"], high)
    loaded = formats.load_examples(tmp_path / "seq.npz")
    assert loaded.vertices.tobytes() == poses.vertices.tobytes()
    formats.save_mesh_sequence(tmp_path / "one.npz", TET_VERTICES.astype(np.float32), TET_FACES)
    with np.load(tmp_path / "one.npz") as raw:
        assert raw["vertices"].shape == (1, 4, 3) and raw["vertices"].dtype == np.float32


@pytest.mark.parametrize(
    ("call", "error", "message"),
    [
        (lambda d: formats.save_mesh(d / "m.stl", TET_VERTICES, TET_FACES), FormatError, r"unknown mesh extension '\.stl'"),
        (lambda d: formats.save_mesh(d / "m.obj", TET_VERTICES, [[0, 1, 4]]), InputError, r"face 0 \[0, 1, 4\] refers to vertex 4"),
        (lambda d: formats.save_mesh(d / "m.ply", TET_VERTICES[:, :2], TET_FACES), InputError, r"m\.ply: vertices must have shape V × 3, got \(4, 2\)"),
        (lambda d: formats.save_mesh(d / "m.obj", np.where(TET_VERTICES == 1, np.nan, TET_VERTICES), TET_FACES),
         InputError, r"m\.obj: vertex 1 has a non-finite coordinate \(nan, 0\.0, 0\.0\) \(3 in all\)"),
        (lambda d: formats.save_mesh(d / "m.obj", np.zeros((0, 3)), TET_FACES), InputError, r"the mesh has no vertices"),
        (lambda d: formats.save_mesh(d / "no" / "m.obj", TET_VERTICES, TET_FACES), FormatError, r"folder .*no does not exist"),
        (lambda d: formats.save_mesh_sequence(d / "s.obj", TET_VERTICES, TET_FACES), FormatError, r"mesh sequences are saved as \.npz"),
        (lambda d: formats.save_mesh_sequence(d / "s.npz", TET_VERTICES, TET_FACES, extra=np.array([{}], dtype=object)),
         InputError, r"array 'extra' holds Python objects"),
        (lambda d: formats.save_mesh_sequence(d / "s.npz", np.zeros((2, 4, 3)) + [[[0], [0], [0], [np.inf]]], TET_FACES),
         InputError, r"s\.npz: frame 0 vertex 3 has a non-finite coordinate \(inf, inf, inf\) \(2 in all\)"),
        (lambda d: formats.load_mesh(d / "m.npz"), FormatError, r"use load_examples for \.npz"),
        (lambda d: formats.load_mesh(d / "m.obj"), FormatError, r"m\.obj: no such file"),
    ],
)
def test_mesh_writers_and_readers_reject(tmp_path, call, error, message):
    with pytest.raises(error, match=message):
        call(tmp_path)
    assert files_in(tmp_path) == []


# --------------------------------------------------------------------------------------------
# Writing safely


def test_atomic_write_moves_file_into_place(tmp_path):
    with formats.atomic_write(tmp_path / "out.npz") as temp:
        assert temp.endswith(".npz") and Path(temp).parent == tmp_path
        assert not Path(temp).exists()
        Path(temp).write_text("data")
    assert files_in(tmp_path) == ["out.npz"] and (tmp_path / "out.npz").read_text() == "data"


@pytest.mark.parametrize("existing", [True, False])
def test_atomic_write_failure_keeps_old_file_and_leaves_nothing(tmp_path, existing):
    target = tmp_path / "out.txt"
    if existing:
        target.write_text("good")
    with pytest.raises(RuntimeError, match="mid-way"):
        with formats.atomic_write(target) as temp:
            Path(temp).write_text("partial")
            raise RuntimeError("mid-way")
    assert files_in(tmp_path) == (["out.txt"] if existing else [])
    if existing:
        assert target.read_text() == "good"


def test_atomic_write_turns_os_errors_into_format_errors(tmp_path):
    (tmp_path / "dir.txt").mkdir()
    with pytest.raises(FormatError, match=r"cannot write .*dir\.txt"):
        with formats.atomic_write(tmp_path / "dir.txt") as temp:
            Path(temp).write_text("x")
    assert files_in(tmp_path) == ["dir.txt"]


def _fail_after(monkeypatch, module, name: str, calls: int) -> None:
    """Make ``module.name`` raise on call number ``calls`` + 1, after writing for real before."""
    original = getattr(module, name)
    count = {"n": 0}

    def failing(*args, **kwargs):
        if count["n"] == calls:
            raise OSError(28, "No space left on device")
        count["n"] += 1
        return original(*args, **kwargs)

    monkeypatch.setattr(module, name, failing)


WRITERS = {
    "examples": lambda p, d: formats.save_examples(p / "out.npz", d["poses"]),
    "sequence": lambda p, d: formats.save_mesh_sequence(p / "out.npz", d["poses"].vertices, d["poses"].faces),
    "track npz": lambda p, d: formats.save_track(p / "out.npz", d["track"]),
    "track csv": lambda p, d: formats.save_track(p / "out.csv", d["track"]),
    "controls": lambda p, d: formats.save_controls(p / "out.txt", [1, 2, 3]),
    "obj": lambda p, d: formats.save_mesh(p / "out.obj", *d["sphere"]),
    "ply": lambda p, d: formats.save_mesh(p / "out.ply", *d["sphere"]),
}
OUTPUTS = {"examples": "out.npz", "sequence": "out.npz", "track npz": "out.npz", "track csv": "out.csv",
           "controls": "out.txt", "obj": "out.obj", "ply": "out.ply"}


@pytest.mark.parametrize("writer", WRITERS)
def test_failed_write_keeps_existing_file(tmp_path, monkeypatch, poses, track, sphere, writer):
    data = {"poses": poses, "track": track, "sphere": sphere}
    target = tmp_path / OUTPUTS[writer]
    target.write_bytes(b"previous good content")
    # Fail mid-way: npz writers after their first array, text/binary writers on the rename.
    if writer in ("examples", "sequence", "track npz"):
        _fail_after(monkeypatch, np.lib.format, "write_array", 1)
    else:
        _fail_after(monkeypatch, os, "replace", 0)
    with pytest.raises(FormatError, match=r"cannot write .*No space left on device"):
        WRITERS[writer](tmp_path, data)
    assert files_in(tmp_path) == [target.name]
    assert target.read_bytes() == b"previous good content"
    monkeypatch.undo()
    WRITERS[writer](tmp_path, data)
    assert files_in(tmp_path) == [target.name] and target.read_bytes() != b"previous good content"


def test_written_npz_never_holds_pickles(tmp_path, poses, track):
    formats.save_examples(tmp_path / "e.npz", poses)
    formats.save_track(tmp_path / "t.npz", track)
    for name in ("e.npz", "t.npz"):
        with np.load(tmp_path / name, allow_pickle=False) as raw:
            for key in raw.files:
                assert raw[key].dtype != object
        assert zipfile.is_zipfile(tmp_path / name)


def test_public_api_is_documented():
    for name in formats.__all__:
        assert getattr(formats, name).__doc__, name
