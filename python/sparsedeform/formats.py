"""Reading and writing example sets, control points, control-point tracks and meshes.

Formats
-------
Example sets (:func:`load_examples`, :func:`save_examples`)
    * ``.npz`` with ``vertices`` (frames × V × 3, or V × 3 for one frame), ``faces`` (T × 3,
      zero-based) and optional ``controls`` (K), ``labels`` (K strings) and ``names`` (one
      string per frame). This is the layout of the shared data sets.
    * a folder of ``.obj``/``.ply`` files with the same triangles, one pose per file, taken
      in natural order of their names (``pose2`` before ``pose10``).
    * a single ``.obj``/``.ply`` file, read as a one-frame set.
Control points (:func:`load_controls`, :func:`save_controls`)
    Text, one zero-based vertex index per line with an optional one-word label after it;
    ``#`` starts a comment, blank lines are ignored. Lines without a label get the label
    ``""``; a file with no label at all has ``labels=None``. An ``.npz`` with a ``controls``
    array (and optional ``labels``) is read too.
Tracks (:func:`load_track`, :func:`save_track`)
    ``.npz`` with ``tracks`` (frames × K × 3), ``visible`` (frames × K bool), ``fps`` and
    optional ``labels``; or ``.csv`` with the columns ``frame,point,x,y,z``, one row per
    visible point per frame, after a comment line ``# fps=30.0 points=20 frames=120`` and an
    optional ``# labels=[...]`` line (a JSON list). Floats are written with ``repr``, so the
    CSV round trip is bit-exact for visible points; invisible points have no row and load as
    NaN.
Meshes (:func:`load_mesh`, :func:`save_mesh`, :func:`save_mesh_sequence`)
    ``.obj`` (text) and ``.ply`` (written binary little-endian; read ASCII or binary, but a
    binary PLY must have the same number of corners in every face, a limit of trimesh).
    float64 (and integer) vertices are written as float64 (OBJ ``%.17g``, PLY ``double``)
    and read back exactly. float32 vertices are written as float32 (OBJ ``%.9g``, PLY
    ``float``): read back (always as float64) and cast to float32 they are exact; the PLY
    ones are exact even as float64.

Every writer goes through :func:`atomic_write`, so a failed write never leaves a partial
file and never replaces an existing one. No reader or writer ever unpickles or pickles.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import numbers
import os
import re
import stat
import uuid
import warnings
import zipfile
import zlib
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, Union

import numpy as np

from .errors import FormatError, InputError

__all__ = [
    "ExampleSet",
    "Track",
    "atomic_write",
    "load_examples",
    "save_examples",
    "load_controls",
    "save_controls",
    "load_track",
    "save_track",
    "load_mesh",
    "save_mesh",
    "save_mesh_sequence",
    "read_file_bytes",
]

PathLike = Union[str, "os.PathLike[str]"]

_MESH_EXTENSIONS = (".obj", ".ply")
_INT_TOKEN = re.compile(r"[+-]?[0-9]+")
# Labels are written as one whitespace-separated token per line in the control-point format.
_BAD_LABEL = re.compile(r"[\s#]")
# Errors numpy/zipfile raise on a damaged archive member (bad CRC, truncated stream, ...).
_NPZ_READ_ERRORS = (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error)
# An .npz member may decompress to at most this many times its compressed size, unless it
# is small (_NPZ_SMALL bytes): real vertex, face and track data compress 1-10 times, and a
# member of all-equal values (a visibility mask) is small; a zip bomb is neither.
_NPZ_MAX_RATIO = 200
_NPZ_SMALL = 64 << 20


# --------------------------------------------------------------------------------------------
# Reading safely


def read_file_bytes(path: PathLike, what: str) -> bytes:
    """The bytes of the regular file ``path``; FormatError naming ``what`` otherwise.

    A FIFO, a device or a folder is refused before it is opened (reading a FIFO would block
    until some other process writes to it).
    """
    p = Path(path)
    try:
        mode = os.stat(p).st_mode
    except FileNotFoundError:
        raise FormatError(f"{p}: no such {what}") from None
    except OSError as exc:
        raise FormatError(f"{p}: cannot read the {what} ({exc.strerror or exc})") from None
    if not stat.S_ISREG(mode):
        kind = "a folder" if stat.S_ISDIR(mode) else "a FIFO" if stat.S_ISFIFO(mode) else "not a regular file"
        raise FormatError(f"{p}: is {kind}, not a {what}")
    try:
        return p.read_bytes()
    except OSError as exc:
        raise FormatError(f"{p}: cannot read the {what} ({exc.strerror or exc})") from None


def _read_npz_member(archive: zipfile.ZipFile, info: zipfile.ZipInfo, path: Path, name: str) -> np.ndarray:
    """One array of an .npz, its npy header checked against the member's sizes first.

    The claimed shape × item size must be exactly the member's declared uncompressed size
    (which zipfile never decompresses past), and that size must be plausible for the
    compressed one, so no header and no zip bomb makes us allocate more than the file holds.
    """
    try:
        with archive.open(info) as handle:
            version = np.lib.format.read_magic(handle)
            if version == (1, 0):
                shape, _, dtype = np.lib.format.read_array_header_1_0(handle)
            else:
                shape, _, dtype = np.lib.format.read_array_header_2_0(handle)
            header = handle.tell()
    except _NPZ_READ_ERRORS as exc:
        raise FormatError(f"{path}: array {name!r} is not a readable npy array ({exc})") from None
    if dtype.hasobject:
        raise FormatError(f"{path}: cannot read array {name!r}: it holds Python objects, and files are never "
                          "unpickled (allow_pickle is off)")
    claim = header + int(np.prod(shape, dtype=object)) * dtype.itemsize
    if claim != info.file_size:
        raise FormatError(
            f"{path}: array {name!r} claims shape {shape} of {dtype} ({claim} bytes with its header), "
            f"but the archive member holds {info.file_size} bytes"
        )
    if info.file_size > _NPZ_SMALL and info.file_size > _NPZ_MAX_RATIO * max(info.compress_size, 1):
        raise FormatError(
            f"{path}: array {name!r} would decompress from {info.compress_size} to {info.file_size} bytes "
            f"(over {_NPZ_MAX_RATIO} times): refused as a likely zip bomb"
        )
    try:
        with archive.open(info) as handle:
            return np.lib.format.read_array(handle, allow_pickle=False)
    except _NPZ_READ_ERRORS as exc:
        raise FormatError(f"{path}: cannot read array {name!r} ({exc})") from None


# --------------------------------------------------------------------------------------------
# Writing safely


@contextlib.contextmanager
def atomic_write(path: PathLike) -> Iterator[str]:
    """Write a file under a temporary name and move it into place only on success.

    The temporary file lives in the destination folder (so :func:`os.replace` is atomic) and
    has the same extension as ``path``, because numpy and trimesh choose a format by extension.
    It is not created here: the body creates it. If the body raises, the temporary file is
    deleted and ``path`` is left as it was.

    Parameters
    ----------
    path
        The file to write.

    Yields
    ------
    str
        The temporary path to write to.

    Raises
    ------
    FormatError
        The destination folder does not exist, or writing or moving the file failed with an
        :class:`OSError` (permission denied, disk full, ``path`` is a folder, ...).
    """
    target = Path(path)
    folder = target.parent
    if not folder.is_dir():
        raise FormatError(f"cannot write {target}: folder {folder} does not exist")
    # A hidden name, so that a crash mid-write leaves nothing that looks like a result.
    temp = folder / f".{target.stem}.{uuid.uuid4().hex[:12]}.tmp{target.suffix}"
    try:
        yield str(temp)
        # Flush to disk before the rename, so a crash cannot leave a complete-looking but
        # empty file behind.
        with open(temp, "rb+") as handle:
            os.fsync(handle.fileno())
        os.replace(temp, target)
    except OSError as exc:
        _remove_quietly(temp)
        raise FormatError(f"cannot write {target}: {exc.strerror or exc}") from exc
    except BaseException:
        _remove_quietly(temp)
        raise


def _remove_quietly(path: Path) -> None:
    with contextlib.suppress(OSError):
        path.unlink()


def _write_npz(path: PathLike, arrays: Mapping[str, np.ndarray]) -> None:
    """Write arrays to a compressed ``.npz``, atomically and without pickles.

    The archive is built with :mod:`zipfile` instead of :func:`numpy.savez` so that no array
    name can clash with ``savez``'s own arguments and no ``.npz`` suffix is appended. Level 1
    deflate is several times faster than the default level and nearly as small on float data
    (float64 holding float32 values shrinks to about 55 %).
    """
    with (
        atomic_write(path) as temp,
        zipfile.ZipFile(temp, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as archive,
    ):
        for name, array in arrays.items():
            with archive.open(f"{name}.npy", "w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.asanyarray(array), allow_pickle=False)


# --------------------------------------------------------------------------------------------
# Validation helpers shared by the data classes, readers and writers


def _first(mask: np.ndarray) -> tuple[int, str]:
    """Index of the first True entry and a note on how many there are in all."""
    hits = np.flatnonzero(mask)
    more = f" ({hits.size} in all)" if hits.size > 1 else ""
    return int(hits[0]), more


def _as_array(values: Any, where: str, what: str) -> np.ndarray:
    try:
        return np.asarray(values)
    except (ValueError, TypeError) as exc:
        raise InputError(f"{where}: {what} is not a rectangular array ({exc})") from exc


def as_real(values: Any, what: str) -> np.ndarray:
    """``values`` as float64, refusing complex (numpy would drop the imaginary part) and
    non-numeric input with an InputError naming ``what``."""
    try:
        array = np.asarray(values)
    except (ValueError, TypeError) as exc:
        raise InputError(f"{what} is not a rectangular array ({exc})") from None
    if array.dtype.kind not in "fiub":
        raise InputError(f"{what} must be real numbers, got dtype {array.dtype}")
    return array.astype(np.float64)


def _as_coordinates(values: Any, where: str, what: str, shape: str) -> np.ndarray:
    """``values`` as a float64 array of the described ``shape``, e.g. ``"F × V × 3"``.

    Only the number of dimensions and the last length (3) are checked here.
    """
    array = _as_array(values, where, what)
    if array.dtype.kind not in "fiu":
        raise InputError(f"{where}: {what} must be numeric, got dtype {array.dtype}")
    if array.ndim != shape.count("×") + 1 or array.shape[-1] != 3:
        raise InputError(f"{where}: {what} must have shape {shape}, got {array.shape}")
    return np.ascontiguousarray(array, dtype=np.float64)


def _check_finite(vertices: np.ndarray, where: str, names: Sequence[str] | None = None) -> None:
    """Raise on the first vertex with a NaN or infinite coordinate.

    Parameters
    ----------
    vertices : (F, V, 3) or (V, 3) float64
    names : list of F str, optional
        Frame names to quote in the message.
    """
    bad = ~np.isfinite(vertices).all(axis=-1)
    if not bad.any():
        return
    index, more = _first(bad.ravel())
    if vertices.ndim == 2:
        place, coordinates = f"vertex {index}", vertices[index]
    else:
        frame, vertex = divmod(index, vertices.shape[1])
        name = f" ({names[frame]})" if names else ""
        place, coordinates = f"frame {frame}{name} vertex {vertex}", vertices[frame, vertex]
    raise InputError(
        f"{where}: {place} has a non-finite coordinate {tuple(coordinates.tolist())}{more}"
    )


def _as_faces(values: Any, n_vertices: int, where: str) -> np.ndarray:
    """Validated triangles as a (T, 3) int64 array.

    Rejects non-integer dtypes, wrong shapes, an empty list, negative or out-of-range
    indices and degenerate triangles (a vertex used twice).
    """
    faces = _as_array(values, where, "faces")
    if faces.dtype.kind not in "iu":
        raise InputError(f"{where}: faces must be integer vertex indices, got dtype {faces.dtype}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise InputError(f"{where}: faces must have shape T × 3 (triangles), got {faces.shape}")
    if faces.shape[0] == 0:
        raise InputError(f"{where}: the mesh has no faces")
    negative = (faces < 0).any(axis=1)
    if negative.any():
        face, more = _first(negative)
        raise InputError(
            f"{where}: face {face} {faces[face].tolist()} has a negative vertex index{more}"
        )
    too_large = (faces >= n_vertices).any(axis=1)
    if too_large.any():
        face, more = _first(too_large)
        raise InputError(
            f"{where}: face {face} {faces[face].tolist()} refers to vertex "
            f"{int(faces[face].max())}, but the mesh has {n_vertices} vertices "
            f"(valid 0..{n_vertices - 1}){more}"
        )
    faces = np.ascontiguousarray(faces, dtype=np.int64)
    degenerate = (
        (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 0] == faces[:, 2])
    )
    if degenerate.any():
        face, more = _first(degenerate)
        raise InputError(
            f"{where}: face {face} {faces[face].tolist()} is degenerate (repeats a vertex){more}"
        )
    return faces


def _as_indices(values: Any, n_vertices: int, where: str) -> np.ndarray:
    """Validated control-point vertex indices as a (K,) int64 array (non-empty, unique)."""
    indices = _as_array(values, where, "controls")
    # Checked first, because an empty list has no integer dtype.
    if indices.size == 0:
        raise InputError(f"{where}: the list of control points is empty")
    if indices.dtype.kind not in "iu":
        raise InputError(f"{where}: controls must be integer vertex indices, got dtype {indices.dtype}")
    if indices.ndim != 1:
        raise InputError(f"{where}: controls must be a 1-D array of indices, got shape {indices.shape}")
    out_of_range = (indices < 0) | (indices >= n_vertices)
    if out_of_range.any():
        entry, more = _first(out_of_range)
        raise InputError(
            f"{where}: control point {entry} is vertex {int(indices[entry])}, out of range for "
            f"a mesh of {n_vertices} vertices (valid 0..{n_vertices - 1}){more}"
        )
    indices = indices.astype(np.int64)
    order = np.argsort(indices, kind="stable")
    repeated = np.flatnonzero(indices[order][1:] == indices[order][:-1])
    if repeated.size:
        first, second = sorted((int(order[repeated[0]]), int(order[repeated[0] + 1])))
        raise InputError(
            f"{where}: control points {first} and {second} are both vertex {int(indices[first])}"
        )
    return indices


def _as_labels(values: Any, count: int, where: str, what: str, of: str) -> list[str]:
    """``values`` as a list of ``count`` strings, one per ``of``."""
    if isinstance(values, np.ndarray):
        if values.dtype.kind != "U" or values.ndim != 1:
            raise InputError(
                f"{where}: {what} must be a 1-D array of strings, got dtype {values.dtype} "
                f"shape {values.shape}"
            )
        values = values.tolist()
    if isinstance(values, str) or not isinstance(values, Sequence):
        raise InputError(f"{where}: {what} must be a list of strings, got {type(values).__name__}")
    labels = list(values)
    if len(labels) != count:
        raise InputError(f"{where}: {len(labels)} {what} for {count} {of}")
    for i, label in enumerate(labels):
        if not isinstance(label, str):
            raise InputError(f"{where}: {what} entry {i} is {type(label).__name__}, not a string")
    return labels


def _vertex_dtype(vertices: np.ndarray) -> np.dtype:
    """float32 stays float32 (no bloat, exact); anything else is stored as float64."""
    return np.dtype(np.float32) if vertices.dtype == np.float32 else np.dtype(np.float64)


def _index_dtype(indices: np.ndarray) -> np.dtype:
    """int32 when every index fits, as in the shared data; int64 otherwise."""
    fits = indices.size == 0 or int(indices.max()) <= np.iinfo(np.int32).max
    return np.dtype(np.int32) if fits else np.dtype(np.int64)


# --------------------------------------------------------------------------------------------
# Example sets


@dataclasses.dataclass(frozen=True, eq=False)
class ExampleSet:
    """Example poses of one mesh: same triangles, one vertex array per frame.

    Construction validates and normalises every field (dtypes below, lists of strings) and
    raises :class:`InputError` on invalid data. Equality is identity (the fields are arrays).

    Attributes
    ----------
    vertices : (F, V, 3) float64
        Vertex positions of every frame.
    faces : (T, 3) int64
        Triangles, zero-based, shared by every frame; none degenerate.
    controls : (K,) int64 or None
        Distinct vertex indices of suggested control points.
    labels : list of K str or None
        A name per control point; only with ``controls``.
    names : list of F str
        A name per frame (the source file name for folders); ``frame0``, ``frame1``, ...
        when left empty.
    source : str
        Where the set was read from, used in error messages.
    """

    vertices: np.ndarray
    faces: np.ndarray
    controls: np.ndarray | None = None
    labels: list[str] | None = None
    names: list[str] = dataclasses.field(default_factory=list)
    source: str = "<memory>"

    def __post_init__(self) -> None:
        where = str(self.source)
        vertices = _as_coordinates(self.vertices, where, "vertices", "F × V × 3")
        n_frames, n_vertices = vertices.shape[:2]
        if n_frames == 0:
            raise InputError(f"{where}: the example set has no frames")
        if n_vertices == 0:
            raise InputError(f"{where}: the mesh has no vertices")
        if isinstance(self.names, np.ndarray) or len(self.names):
            names = _as_labels(self.names, n_frames, where, "names", "frames")
        else:
            names = [f"frame{i}" for i in range(n_frames)]
        _check_finite(vertices, where, names)
        faces = _as_faces(self.faces, n_vertices, where)
        controls = None if self.controls is None else _as_indices(self.controls, n_vertices, where)
        labels = None
        if self.labels is not None:
            if controls is None:
                raise InputError(f"{where}: labels are given but there are no controls")
            labels = _as_labels(self.labels, controls.size, where, "labels", "control points")
        for name, value in [
            ("vertices", vertices),
            ("faces", faces),
            ("controls", controls),
            ("labels", labels),
            ("names", names),
            ("source", where),
        ]:
            object.__setattr__(self, name, value)

    @property
    def n_frames(self) -> int:
        """Number of frames F."""
        return self.vertices.shape[0]

    @property
    def n_vertices(self) -> int:
        """Number of vertices V of every frame."""
        return self.vertices.shape[1]

    @property
    def n_faces(self) -> int:
        """Number of triangles T."""
        return self.faces.shape[0]


def load_examples(path: PathLike) -> ExampleSet:
    """Read an example set from an ``.npz``, a folder of meshes or a single mesh file.

    Parameters
    ----------
    path
        An ``.npz`` file (see the module docstring), a folder of ``.obj``/``.ply`` files
        (extensions in any case; other files are ignored) or one ``.obj``/``.ply`` file.

    Returns
    -------
    ExampleSet
        With ``vertices`` (F, V, 3) float64 and ``faces`` (T, 3) int64. Mesh files are read
        without any vertex reordering or merging; polygons are fan-triangulated.

    Raises
    ------
    FormatError
        Missing path, unknown extension, no meshes in the folder, a file that cannot be
        parsed, a missing array.
    InputError
        Invalid content: wrong shapes or dtypes, non-finite coordinates, bad or degenerate
        faces, frames that do not share the first frame's triangles, bad controls.
    """
    source = Path(path)
    if source.is_dir():
        return _load_mesh_folder(source)
    if not source.exists():
        raise FormatError(f"{source}: no such file or folder")
    ext = source.suffix.lower()
    if ext == ".npz":
        return _load_npz_examples(source)
    if ext in _MESH_EXTENSIONS:
        vertices, faces = _read_mesh_file(source)
        return ExampleSet(vertices[None], faces, names=[source.name], source=str(source))
    raise FormatError(
        f"{source}: unknown extension {source.suffix!r} (expected .npz, .obj, .ply or a folder)"
    )


def _natural_key(name: str) -> tuple[tuple[int | str, ...], str]:
    # re.split with a group alternates text and digit runs, so the tuples compare type-safely.
    parts = re.split(r"([0-9]+)", name)
    return tuple(int(p) if i % 2 else p.lower() for i, p in enumerate(parts)), name


def _load_mesh_folder(folder: Path) -> ExampleSet:
    files = sorted(
        (p for p in folder.iterdir() if p.suffix.lower() in _MESH_EXTENSIONS and p.is_file()),
        key=lambda p: _natural_key(p.name),
    )
    if not files:
        raise FormatError(f"{folder}: folder holds no .obj or .ply meshes")
    frames = []
    reference_faces: np.ndarray | None = None
    for file in files:
        vertices, faces = _read_mesh_file(file)
        if reference_faces is None:
            reference_faces = faces
        else:
            _check_same_topology(file, vertices, faces, files[0].name, frames[0], reference_faces)
        frames.append(vertices)
    return ExampleSet(
        np.stack(frames), reference_faces, names=[p.name for p in files], source=str(folder)
    )


def _check_same_topology(
    file: Path,
    vertices: np.ndarray,
    faces: np.ndarray,
    reference_name: str,
    reference_vertices: np.ndarray,
    reference_faces: np.ndarray,
) -> None:
    if len(vertices) != len(reference_vertices):
        raise InputError(
            f"{file}: {len(vertices)} vertices, but {reference_name} has {len(reference_vertices)}"
        )
    if len(faces) != len(reference_faces):
        raise InputError(
            f"{file}: {len(faces)} triangles, but {reference_name} has {len(reference_faces)}"
        )
    differs = (faces != reference_faces).any(axis=1)
    if differs.any():
        face, more = _first(differs)
        raise InputError(
            f"{file}: face {face} is {faces[face].tolist()}, but in {reference_name} it is "
            f"{reference_faces[face].tolist()}{more}"
        )


def _load_npz_examples(path: Path) -> ExampleSet:
    arrays = _read_npz(path, required=("vertices", "faces"), optional=("controls", "labels", "names"))
    vertices = arrays["vertices"]
    if vertices.ndim == 2:
        vertices = vertices[None]
    elif vertices.ndim != 3:
        raise InputError(
            f"{path}: vertices must have shape F × V × 3 or V × 3, got {vertices.shape}"
        )
    return ExampleSet(
        vertices,
        arrays["faces"],
        controls=arrays.get("controls"),
        labels=arrays.get("labels"),
        names=arrays.get("names", []),
        source=str(path),
    )


def _read_npz(path: Path, required: Sequence[str], optional: Sequence[str] = ()) -> dict[str, np.ndarray]:
    """The named arrays of an ``.npz``; absent optional ones are left out of the result."""
    if not path.exists():
        raise FormatError(f"{path}: no such file")
    if not path.is_file():
        raise FormatError(f"{path}: is not a regular file")
    if not zipfile.is_zipfile(path):
        raise FormatError(f"{path}: not an .npz archive (not a zip file)")
    try:
        archive = zipfile.ZipFile(path)
    except _NPZ_READ_ERRORS as exc:
        raise FormatError(f"{path}: cannot open .npz archive ({exc})") from exc
    with archive:
        # Members by array name; members nobody asked for are never decompressed.
        members = {info.filename.removesuffix(".npy"): info for info in archive.infolist()}
        missing = [name for name in required if name not in members]
        if missing:
            raise FormatError(
                f"{path}: missing array(s) {', '.join(map(repr, missing))} "
                f"(found {', '.join(map(repr, members)) or 'none'})"
            )
        return {name: _read_npz_member(archive, members[name], path, name)
                for name in [*required, *(n for n in optional if n in members)]}


def npz_names(path: PathLike) -> list[str]:
    """The array names of an .npz archive, without reading any of them."""
    p = Path(path)
    try:
        with zipfile.ZipFile(p) as archive:
            return [info.filename.removesuffix(".npy") for info in archive.infolist()]
    except _NPZ_READ_ERRORS as exc:
        raise FormatError(f"{p}: not a readable .npz archive ({exc})") from None


def save_examples(path: PathLike, example_set: ExampleSet) -> None:
    """Write an example set as ``.npz`` (the layout :func:`load_examples` reads).

    Vertices are stored as float64, so the round trip is exact; faces and controls as int32
    when they fit. ``source`` is not stored.

    Parameters
    ----------
    path
        Destination, ending in ``.npz``.
    example_set
        The set to write.
    """
    target = Path(path)
    if not isinstance(example_set, ExampleSet):
        raise InputError(f"{target}: expected an ExampleSet, got {type(example_set).__name__}")
    if target.suffix.lower() != ".npz":
        raise FormatError(f"{target}: example sets are saved as .npz, got {target.suffix!r}")
    arrays: dict[str, np.ndarray] = {
        "vertices": example_set.vertices.astype(np.float64),
        "faces": example_set.faces.astype(_index_dtype(example_set.faces)),
        "names": np.array(example_set.names, dtype=np.str_),
    }
    if example_set.controls is not None:
        arrays["controls"] = example_set.controls.astype(_index_dtype(example_set.controls))
    if example_set.labels is not None:
        arrays["labels"] = np.array(example_set.labels, dtype=np.str_)
    _write_npz(target, arrays)


# --------------------------------------------------------------------------------------------
# Mesh files


def _read_mesh_file(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Read one ``.obj``/``.ply`` mesh exactly as stored, polygons fan-triangulated.

    trimesh does the parsing; the file is also checked independently, because trimesh
    silently drops faces of fewer than 3 vertices, reads truncated ASCII PLY without
    complaint and wraps some bad OBJ indices around.

    Returns
    -------
    vertices : (V, 3) float64
    faces : (T, 3) int64
    """
    if not path.is_file():
        raise FormatError(f"{path}: no such file")
    ext = path.suffix.lower()
    if ext == ".obj":
        n_vertices, sizes = _scan_obj(path)
        n_polygons = len(sizes)
    else:
        n_vertices, n_polygons = _ply_header_counts(path)
    if n_vertices == 0:
        raise InputError(f"{path}: the mesh has no vertices")
    if n_polygons == 0:
        raise InputError(f"{path}: the mesh has no faces")
    import trimesh  # here, not at the top: it takes a second to import

    try:
        # trimesh warns while building texture visuals, which are discarded here.
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            mesh = trimesh.load(
                str(path),
                file_type=ext[1:],
                process=False,
                force="mesh",
                maintain_order=True,  # OBJ: keep the file's vertex order, even with UVs
                fix_texture=False,  # PLY: never split vertices along UV seams
                skip_materials=True,
            )
        vertices = np.asarray(mesh.vertices, dtype=np.float64)
        faces = np.asarray(mesh.faces, dtype=np.int64).reshape(-1, 3)
    except Exception as exc:  # trimesh's parsers raise all kinds of errors on malformed input
        hint = "; corrupt, truncated, or a binary PLY with faces of mixed sizes" if ext == ".ply" else ""
        raise FormatError(f"{path}: cannot parse {ext} mesh ({type(exc).__name__}: {exc}{hint})") from exc
    if len(vertices) != n_vertices and ext == ".obj":
        # trimesh drops or duplicates OBJ vertices when negative (relative) face indices come
        # with texture coordinates; refuse rather than return a renumbered mesh.
        raise FormatError(
            f"{path}: the file has {n_vertices} vertices but trimesh read {len(vertices)}; it "
            "cannot be read without renumbering vertices (negative indices with texture "
            "coordinates?)"
        )
    if len(vertices) != n_vertices:
        raise FormatError(
            f"{path}: the header declares {n_vertices} vertices but {len(vertices)} were read "
            "(truncated file?)"
        )
    if ext == ".ply":
        sizes = _ply_polygon_sizes(mesh, path, n_polygons)
    n_triangles = int(np.sum(sizes - 2))
    if len(faces) != n_triangles:
        raise FormatError(
            f"{path}: {n_polygons} faces should give {n_triangles} triangles, but {len(faces)} were read"
        )
    return vertices, faces


def _scan_obj(path: Path) -> tuple[int, np.ndarray]:
    """Count the vertices of an OBJ and check its faces.

    Returns
    -------
    n_vertices : int
    sizes : (P,) int64
        Number of corners of every face.
    """
    n_vertices = 0
    sizes: list[int] = []
    # (index, -line) of the largest index, checked once all vertices are counted; the negated
    # line makes ties report the first line.
    largest = (0, 0)
    try:
        with open(path, "rb") as handle:
            for line_no, line in enumerate(handle, 1):
                keyword = line[:2]
                if keyword in (b"v ", b"v\t"):
                    n_vertices += 1
                elif keyword in (b"f ", b"f\t"):
                    corners = line.split()[1:]
                    if len(corners) < 3:
                        raise InputError(
                            f"{path} line {line_no}: a face with {len(corners)} vertices cannot "
                            "be triangulated (3 or more needed)"
                        )
                    for corner in corners:
                        token = corner.split(b"/", 1)[0]
                        if not _INT_TOKEN.fullmatch(token.decode("ascii", "replace")):
                            raise FormatError(
                                f"{path} line {line_no}: face vertex {corner.decode(errors='replace')!r} "
                                "is not an integer index"
                            )
                        index = int(token)
                        # OBJ indices are 1-based; negative ones count back from the last vertex.
                        if index == 0 or index < -n_vertices:
                            raise InputError(
                                f"{path} line {line_no}: face refers to vertex {index}, but only "
                                f"{n_vertices} vertices precede it (OBJ indices start at 1)"
                            )
                        largest = max(largest, (index, -line_no))
                    sizes.append(len(corners))
    except OSError as exc:
        raise FormatError(f"{path}: cannot read ({exc.strerror or exc})") from exc
    if largest[0] > n_vertices:
        raise InputError(
            f"{path} line {-largest[1]}: face refers to vertex {largest[0]}, but the file has "
            f"{n_vertices} vertices (OBJ indices start at 1)"
        )
    return n_vertices, np.array(sizes, dtype=np.int64)


def _ply_header_counts(path: Path) -> tuple[int, int]:
    """Numbers of vertices and faces declared in a PLY header."""
    try:
        with open(path, "rb") as handle:
            if handle.readline().strip() != b"ply":
                raise FormatError(f"{path}: not a PLY file (no 'ply' magic line)")
            counts = {}
            for line in handle:
                words = line.split()
                if words[:1] == [b"end_header"]:
                    break
                if words[:1] == [b"element"]:
                    if len(words) != 3 or not words[2].isdigit():
                        raise FormatError(f"{path}: bad PLY header line {line.strip()!r}")
                    counts[words[1]] = int(words[2])
            else:
                raise FormatError(f"{path}: PLY header has no 'end_header' line")
    except OSError as exc:
        raise FormatError(f"{path}: cannot read ({exc.strerror or exc})") from exc
    return counts.get(b"vertex", 0), counts.get(b"face", 0)


def _ply_polygon_sizes(mesh: trimesh.Trimesh, path: Path, n_faces: int) -> np.ndarray:
    """Number of corners of every face trimesh read from a PLY, shape (n_faces,) int64.

    Only trimesh's raw element data (``metadata['_ply_raw']``) shows faces it dropped.
    """
    face = mesh.metadata.get("_ply_raw", {}).get("face", {})
    data = face.get("data")
    lists = None
    if isinstance(data, dict):  # ASCII: ragged lists come as an object array
        lists = next((data[k] for k in ("vertex_indices", "vertex_index") if k in data), None)
    elif isinstance(data, np.ndarray) and data.dtype.names:  # binary: one list length for all
        name = next((k for k in ("vertex_indices", "vertex_index") if k in data.dtype.names), None)
        lists = None if name is None else data[name]["f1"]
    if lists is None:
        raise FormatError(f"{path}: no readable 'vertex_indices' list in the PLY face element")
    if lists.dtype == object:
        sizes = np.array([len(corners) for corners in lists], dtype=np.int64)
    else:
        sizes = np.full(len(lists), 1 if lists.ndim == 1 else lists.shape[1], dtype=np.int64)
    if len(sizes) != n_faces:
        raise FormatError(
            f"{path}: the header declares {n_faces} faces but {len(sizes)} were read (truncated file?)"
        )
    if (sizes < 3).any():
        index, more = _first(sizes < 3)
        raise InputError(
            f"{path}: face {index} has {sizes[index]} vertices and cannot be triangulated "
            f"(3 or more needed){more}"
        )
    return sizes


def load_mesh(path: PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read one ``.obj`` or ``.ply`` mesh, without reordering or merging vertices.

    Returns
    -------
    vertices : (V, 3) float64
    faces : (T, 3) int64
        Polygons fan-triangulated; validated like :class:`ExampleSet` faces.
    """
    source = Path(path)
    if source.suffix.lower() not in _MESH_EXTENSIONS:
        raise FormatError(
            f"{source}: unknown mesh extension {source.suffix!r} (expected .obj or .ply; "
            "use load_examples for .npz)"
        )
    vertices, faces = _read_mesh_file(source)
    _check_finite(vertices, str(source))
    return vertices, _as_faces(faces, len(vertices), str(source))


def _checked_mesh(vertices: Any, faces: Any, where: str) -> tuple[np.ndarray, np.ndarray]:
    """Validated (V, 3) vertices in their storage dtype and (T, 3) int64 faces."""
    array = _as_array(vertices, where, "vertices")
    coordinates = _as_coordinates(array, where, "vertices", "V × 3")
    if coordinates.shape[0] == 0:
        raise InputError(f"{where}: the mesh has no vertices")
    _check_finite(coordinates, where)
    return array.astype(_vertex_dtype(array)), _as_faces(faces, len(coordinates), where)


def save_mesh(path: PathLike, vertices: Any, faces: Any) -> None:
    """Write one triangle mesh as ``.obj`` or binary little-endian ``.ply``.

    float32 vertices are written as float32 (OBJ ``%.9g``, PLY ``float``), all others as
    float64 (OBJ ``%.17g``, PLY ``double``). :func:`load_mesh` gives float64 back exactly, and
    float32 back exactly once cast to float32 (``%.9g`` is float32's round-trip precision).

    Parameters
    ----------
    path
        Destination; the extension (``.obj``/``.ply``, any case) picks the format.
    vertices : (V, 3) float
    faces : (T, 3) int
        Zero-based triangles.
    """
    target = Path(path)
    ext = target.suffix.lower()
    if ext not in _MESH_EXTENSIONS:
        raise FormatError(f"{target}: unknown mesh extension {target.suffix!r} (expected .obj or .ply)")
    vertices, faces = _checked_mesh(vertices, faces, str(target))
    with atomic_write(target) as temp:
        if ext == ".obj":
            _write_obj(temp, vertices, faces)
        else:
            _write_ply(temp, vertices, faces)


def _write_obj(path: str, vertices: np.ndarray, faces: np.ndarray) -> None:
    digits = 9 if vertices.dtype == np.float32 else 17
    # One %-format over the whole array is much faster than formatting line by line.
    vertex_lines = (f"v %.{digits}g %.{digits}g %.{digits}g\n" * len(vertices)) % tuple(
        vertices.astype(np.float64).ravel().tolist()
    )
    face_lines = ("f %d %d %d\n" * len(faces)) % tuple((faces + 1).ravel().tolist())
    with open(path, "w", encoding="ascii", newline="\n") as handle:
        handle.write("# written by sparsedeform\n")
        handle.write(vertex_lines)
        handle.write(face_lines)


def _write_ply(path: str, vertices: np.ndarray, faces: np.ndarray) -> None:
    scalar = "float" if vertices.dtype == np.float32 else "double"
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment written by sparsedeform\n"
        f"element vertex {len(vertices)}\n"
        f"property {scalar} x\nproperty {scalar} y\nproperty {scalar} z\n"
        f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    packed = np.empty(len(faces), dtype=[("count", "u1"), ("corners", "<i4", (3,))])
    packed["count"] = 3
    packed["corners"] = faces
    with open(path, "wb") as handle:
        handle.write(header.encode("ascii"))
        handle.write(vertices.astype(vertices.dtype.newbyteorder("<")).tobytes())
        handle.write(packed.tobytes())


def save_mesh_sequence(path: PathLike, vertices_frames: Any, faces: Any, **extra_arrays: Any) -> None:
    """Write frames of one mesh as ``.npz``, readable by :func:`load_examples`.

    Parameters
    ----------
    path
        Destination, ending in ``.npz``.
    vertices_frames : (F, V, 3) or (V, 3) float
        Stored as (F, V, 3), float32 if given as float32, float64 otherwise.
    faces : (T, 3) int
        Stored as int32 when the indices fit.
    **extra_arrays
        More arrays to store under their keyword names (``vertices_high=...``); object
        arrays are refused.
    """
    target = Path(path)
    where = str(target)
    if target.suffix.lower() != ".npz":
        raise FormatError(f"{target}: mesh sequences are saved as .npz, got {target.suffix!r}")
    array = _as_array(vertices_frames, where, "vertices")
    if array.ndim == 2:
        array = array[None]
    coordinates = _as_coordinates(array, where, "vertices", "F × V × 3")
    if coordinates.shape[0] == 0 or coordinates.shape[1] == 0:
        raise InputError(f"{where}: vertices of shape {coordinates.shape} hold no frames or no vertices")
    _check_finite(coordinates, where)
    faces = _as_faces(faces, coordinates.shape[1], where)
    arrays = {"vertices": array.astype(_vertex_dtype(array)), "faces": faces.astype(_index_dtype(faces))}
    for name, value in extra_arrays.items():
        extra = _as_array(value, where, name)
        if extra.dtype.hasobject:
            raise InputError(f"{where}: array {name!r} holds Python objects, which are never pickled")
        arrays[name] = extra
    _write_npz(target, arrays)


# --------------------------------------------------------------------------------------------
# Control points


def load_controls(
    path_or_examples: PathLike | ExampleSet, n_vertices: int
) -> tuple[np.ndarray, list[str] | None]:
    """Read control-point vertex indices and their optional labels.

    Parameters
    ----------
    path_or_examples
        A text file (see the module docstring), an ``.npz`` with a ``controls`` array and
        optional ``labels``, or an :class:`ExampleSet` whose controls to take.
    n_vertices
        Vertex count of the mesh; every index must be below it.

    Returns
    -------
    indices : (K,) int64
        Distinct vertex indices, in file order.
    labels : list of K str or None
        ``None`` when no label is given at all; in text files, lines without a label get
        ``""``.

    Raises
    ------
    FormatError
        Missing or unreadable file, a token that is not an integer, a line with more than
        two fields, no ``controls`` array.
    InputError
        An index that is negative or not below ``n_vertices``, a repeated index, no control
        points at all.
    """
    if isinstance(n_vertices, bool) or not isinstance(n_vertices, numbers.Integral) or n_vertices < 1:
        raise InputError(f"n_vertices must be a positive integer, got {n_vertices!r}")
    n_vertices = int(n_vertices)
    if isinstance(path_or_examples, ExampleSet):
        examples = path_or_examples
        if examples.controls is None:
            raise InputError(f"{examples.source}: the example set has no control points")
        indices = _as_indices(examples.controls, n_vertices, examples.source)
        return indices, None if examples.labels is None else list(examples.labels)
    source = Path(path_or_examples)
    if source.suffix.lower() == ".npz":
        arrays = _read_npz(source, required=("controls",), optional=("labels",))
        indices = _as_indices(arrays["controls"], n_vertices, str(source))
        if "labels" not in arrays:
            return indices, None
        return indices, _as_labels(arrays["labels"], indices.size, str(source), "labels", "control points")
    return _read_controls_text(source, n_vertices)


def _read_controls_text(path: Path, n_vertices: int) -> tuple[np.ndarray, list[str] | None]:
    if not path.is_file():
        raise FormatError(f"{path}: no such file")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise FormatError(f"{path}: cannot read as UTF-8 text ({exc})") from exc
    indices: list[int] = []
    labels: list[str] = []
    line_of: dict[int, int] = {}
    for line_no, line in enumerate(text.splitlines(), 1):
        fields = line.split("#", 1)[0].split()
        if not fields:
            continue
        if len(fields) > 2:
            raise FormatError(
                f"{path} line {line_no}: expected '<vertex index> [label]', got {len(fields)} fields"
            )
        token = fields[0]
        if not _INT_TOKEN.fullmatch(token):
            raise FormatError(f"{path} line {line_no}: {token!r} is not an integer vertex index")
        index = int(token)
        if index < 0:
            raise InputError(f"{path} line {line_no}: vertex index {index} is negative")
        if index >= n_vertices:
            raise InputError(
                f"{path} line {line_no}: vertex index {index} is out of range for a mesh of "
                f"{n_vertices} vertices (valid 0..{n_vertices - 1})"
            )
        if index in line_of:
            raise InputError(f"{path}: vertex {index} is listed twice (lines {line_of[index]} and {line_no})")
        line_of[index] = line_no
        indices.append(index)
        labels.append(fields[1] if len(fields) == 2 else "")
    if not indices:
        raise InputError(f"{path}: the file lists no control points")
    return np.array(indices, dtype=np.int64), labels if any(labels) else None


def save_controls(path: PathLike, indices: Any, labels: Sequence[str] | None = None) -> None:
    """Write control points in the text format :func:`load_controls` reads.

    Parameters
    ----------
    path
        Destination text file (not ``.npz``).
    indices : (K,) int
        Distinct, non-negative vertex indices.
    labels : list of K str, optional
        One-word labels (no whitespace, no ``#``). An empty label writes a bare index, so a
        list of only empty labels loads back as ``None``.
    """
    target = Path(path)
    where = str(target)
    if target.suffix.lower() == ".npz":
        raise FormatError(f"{target}: save_controls writes text; store controls in .npz with save_examples")
    # No mesh is known here, so only the upper bound of the index range goes unchecked.
    checked = _as_indices(indices, np.iinfo(np.int64).max, where)
    names = [""] * checked.size
    if labels is not None:
        names = _as_labels(labels, checked.size, where, "labels", "control points")
        for i, label in enumerate(names):
            if _BAD_LABEL.search(label):
                raise InputError(f"{where}: label {i} {label!r} contains whitespace or '#'")
    lines = ["# sparsedeform control points: vertex index, optional label\n"]
    lines += [f"{index} {label}\n" if label else f"{index}\n" for index, label in zip(checked.tolist(), names)]
    with atomic_write(target) as temp, open(temp, "w", encoding="utf-8", newline="\n") as handle:
        handle.writelines(lines)


# --------------------------------------------------------------------------------------------
# Tracks


@dataclasses.dataclass(frozen=True, eq=False)
class Track:
    """Positions of K control points over a number of frames.

    Construction validates and normalises the fields and raises :class:`InputError` on
    invalid data. Equality is identity (the fields are arrays).

    Attributes
    ----------
    positions : (F, K, 3) float64
        Point positions; finite where visible, anything (NaN, say) where not.
    visible : (F, K) bool
        Whether each point is seen in each frame. Integer arrays of 0 and 1 are accepted.
    fps : float
        Frames per second, finite and positive.
    labels : list of K str or None
        A name per point.
    """

    positions: np.ndarray
    visible: np.ndarray
    fps: float
    labels: list[str] | None = None

    def __post_init__(self) -> None:
        where = "track"
        positions = _as_coordinates(self.positions, where, "positions", "F × K × 3")
        n_frames, n_points = positions.shape[:2]
        if n_frames == 0 or n_points == 0:
            raise InputError(f"{where}: positions of shape {positions.shape} hold no frames or no points")
        visible = _as_array(self.visible, where, "visible")
        if visible.dtype.kind in "iu" and np.isin(visible, (0, 1)).all():
            visible = visible.astype(bool)
        if visible.dtype != bool:
            raise InputError(f"{where}: visible must be boolean, got dtype {visible.dtype}")
        if visible.shape != (n_frames, n_points):
            raise InputError(
                f"{where}: visible has shape {visible.shape}, but positions have "
                f"{n_frames} frames × {n_points} points"
            )
        bad = visible & ~np.isfinite(positions).all(axis=2)
        if bad.any():
            index, more = _first(bad.ravel())
            frame, point = divmod(index, n_points)
            raise InputError(
                f"{where}: frame {frame} point {point} is visible but its position "
                f"{tuple(positions[frame, point].tolist())} is not finite{more}"
            )
        fps = self.fps
        if isinstance(fps, np.ndarray) and fps.size == 1:
            fps = fps.reshape(()).item()
        if isinstance(fps, bool) or not isinstance(fps, numbers.Real) or not np.isfinite(fps) or fps <= 0:
            raise InputError(f"{where}: fps must be a finite number > 0, got {fps!r}")
        labels = None if self.labels is None else _as_labels(self.labels, n_points, where, "labels", "points")
        object.__setattr__(self, "positions", positions)
        object.__setattr__(self, "visible", np.ascontiguousarray(visible))
        object.__setattr__(self, "fps", float(fps))
        object.__setattr__(self, "labels", labels)

    @property
    def n_frames(self) -> int:
        """Number of frames F."""
        return self.positions.shape[0]

    @property
    def n_points(self) -> int:
        """Number of control points K."""
        return self.positions.shape[1]


def load_track(path: PathLike) -> Track:
    """Read a track from ``.npz`` or ``.csv`` (see the module docstring).

    Raises
    ------
    FormatError
        Missing file, unknown extension, missing arrays, missing or malformed header,
        metadata or numbers (with the line).
    InputError
        Invalid content: shapes that disagree, a bad fps, a frame or point index out of
        range, a repeated (frame, point) row, a visible point that is not finite.
    """
    source = Path(path)
    ext = source.suffix.lower()
    if ext not in (".npz", ".csv"):
        raise FormatError(f"{source}: unknown track extension {source.suffix!r} (expected .npz or .csv)")
    if not source.is_file():
        raise FormatError(f"{source}: no such file")
    if ext == ".csv":
        return _read_track_csv(source)
    arrays = _read_npz(source, required=("tracks", "visible", "fps"), optional=("labels",))
    if arrays["fps"].size != 1:
        raise InputError(f"{source}: fps must be a single number, got shape {arrays['fps'].shape}")
    return _track_from(source, arrays["tracks"], arrays["visible"], arrays["fps"], arrays.get("labels"))


def _track_from(path: Path, *fields: Any) -> Track:
    """A :class:`Track` of ``fields``, its validation errors naming ``path``."""
    try:
        return Track(*fields)
    except InputError as exc:
        raise InputError(f"{path}: {str(exc).removeprefix('track: ')}") from exc


def _read_track_csv(path: Path) -> Track:
    """The CSV form, parsed and validated by the core (``track_format.rs``), as the viewer does."""
    from . import _core

    data = read_file_bytes(path, "track file")
    try:
        positions, visible, fps, labels = _core.parse_track_csv(data)
    except FormatError as exc:
        raise FormatError(f"{path}: {exc}") from None
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None
    return _track_from(path, positions, visible, fps, labels)


def save_track(path: PathLike, track: Track) -> None:
    """Write a track as ``.npz`` or ``.csv``, chosen by the extension.

    The ``.npz`` keeps every value, invisible ones included. The ``.csv`` writes one row per
    visible point with ``repr`` floats, so visible positions, fps and labels load back
    bit-exactly and invisible positions load back as NaN.

    Parameters
    ----------
    path
        Destination ending in ``.npz`` or ``.csv``.
    track
        The track to write.
    """
    target = Path(path)
    ext = target.suffix.lower()
    if ext == ".npz":
        arrays = {"tracks": track.positions, "visible": track.visible, "fps": np.float64(track.fps)}
        if track.labels is not None:
            arrays["labels"] = np.array(track.labels, dtype=np.str_)
        _write_npz(target, arrays)
        return
    if ext != ".csv":
        raise FormatError(f"{target}: unknown track extension {target.suffix!r} (expected .npz or .csv)")
    lines = [
        "# sparsedeform track: one row per visible point per frame\n",
        f"# fps={track.fps!r} points={track.n_points} frames={track.n_frames}\n",
    ]
    if track.labels is not None:
        lines.append(f"# labels={json.dumps(track.labels, ensure_ascii=False)}\n")
    lines.append("frame,point,x,y,z\n")
    positions = track.positions.tolist()  # python floats, whose repr is the shortest exact form
    for frame, point in zip(*np.nonzero(track.visible)):
        x, y, z = positions[frame][point]
        lines.append(f"{frame},{point},{x!r},{y!r},{z!r}\n")
    with atomic_write(target) as temp, open(temp, "w", encoding="utf-8", newline="\n") as handle:
        handle.writelines(lines)
