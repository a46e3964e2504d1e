"""A small deterministic software renderer for comparison figures (no GPU, no display).

:func:`render` rasterises a triangle mesh with an orthographic camera, a z-buffer and Lambert
shading of interpolated vertex normals, all in numpy; :func:`write_png` stores an RGB image
(zlib, no imaging library needed). :func:`detail_figure` trains a model with details, predicts
one held-out pose in every detail mode and renders truth and predictions side by side; run it
as ``python -m sparsedeform.render`` (see ``--help``).
"""

from __future__ import annotations

import argparse
import struct
import sys
import zlib
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from . import _core
from .errors import InputError

__all__ = ["view_rotation", "render", "write_png", "detail_figure"]


def view_rotation(azimuth: float, elevation: float) -> np.ndarray:
    """``camera_from_world`` (3, 3) for a camera turned ``azimuth`` degrees about y, then
    ``elevation`` about x; the camera looks along −z."""
    a, e = np.radians(azimuth), np.radians(elevation)
    ry = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    rx = np.array([[1, 0, 0], [0, np.cos(e), -np.sin(e)], [0, np.sin(e), np.cos(e)]])
    return rx @ ry


def render(vertices, faces, *, camera_from_world: np.ndarray, centre, half_size: float,
           width: int = 320, height: int = 320, colour=(0.82, 0.80, 0.76),
           light=(0.3, 0.4, 1.0)) -> np.ndarray:
    """(height, width, 3) uint8 image of the mesh (white background).

    The camera is orthographic: world point ``p`` maps to ``camera_from_world @ (p − centre)``,
    and the square of half side ``half_size`` around the centre fills the shorter image side.
    Pixels are shaded ``ambient + diffuse · max(0, n·l)`` with the vertex normals (angle
    weighted) interpolated over each triangle; back faces are shaded by their flipped normal.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    normals = _core.vertex_normals(np.ascontiguousarray(v), f, "angle") @ camera_from_world.T
    q = (v - np.asarray(centre, dtype=np.float64)) @ camera_from_world.T
    scale = 0.5 * min(width, height) / half_size
    px = q[:, 0] * scale + 0.5 * width
    py = -q[:, 1] * scale + 0.5 * height
    depth = q[:, 2]  # larger is nearer (the camera looks along −z)
    a, b, c = f[:, 0], f[:, 1], f[:, 2]
    x0 = np.floor(np.minimum(np.minimum(px[a], px[b]), px[c])).astype(np.int64)
    x1 = np.ceil(np.maximum(np.maximum(px[a], px[b]), px[c])).astype(np.int64)
    y0 = np.floor(np.minimum(np.minimum(py[a], py[b]), py[c])).astype(np.int64)
    y1 = np.ceil(np.maximum(np.maximum(py[a], py[b]), py[c])).astype(np.int64)
    zbuf = np.full(width * height, -np.inf)
    nbuf = np.zeros((width * height, 3))
    span = np.maximum(x1 - x0, y1 - y0)
    # Triangles grouped by their pixel span, each group rasterised in one vectorised step.
    for s in np.unique(span):
        sel = np.flatnonzero(span == s)
        if s <= 0 or sel.size == 0:
            continue
        for chunk in np.array_split(sel, max(1, sel.size * (s + 1) ** 2 // 2_000_000 + 1)):
            ox, oy = np.meshgrid(np.arange(s + 1), np.arange(s + 1))
            gx = (x0[chunk, None] + ox.ravel()[None]).ravel()
            gy = (y0[chunk, None] + oy.ravel()[None]).ravel()
            t = np.repeat(chunk, (s + 1) ** 2)
            cx, cy = gx + 0.5, gy + 0.5
            ax, ay, bx, by, qx, qy = px[a[t]], py[a[t]], px[b[t]], py[b[t]], px[c[t]], py[c[t]]
            det = (bx - ax) * (qy - ay) - (qx - ax) * (by - ay)
            ok = np.abs(det) > 1e-12
            with np.errstate(divide="ignore", invalid="ignore"):
                w1 = ((cx - ax) * (qy - ay) - (qx - ax) * (cy - ay)) / det
                w2 = ((bx - ax) * (cy - ay) - (cx - ax) * (by - ay)) / det
            w0 = 1.0 - w1 - w2
            inside = ok & (w0 >= -1e-9) & (w1 >= -1e-9) & (w2 >= -1e-9) & (gx >= 0) & (gx < width) & (gy >= 0) & (gy < height)
            if not inside.any():
                continue
            t, gx, gy, w0, w1, w2 = t[inside], gx[inside], gy[inside], w0[inside], w1[inside], w2[inside]
            z = w0 * depth[a[t]] + w1 * depth[b[t]] + w2 * depth[c[t]]
            pix = gy * width + gx
            # Keep the nearest candidate per pixel (stable: ties by candidate order).
            order = np.lexsort((-z, pix))
            pix, z, t, w0, w1, w2 = pix[order], z[order], t[order], w0[order], w1[order], w2[order]
            first = np.ones(pix.size, dtype=bool)
            first[1:] = pix[1:] != pix[:-1]
            pix, z, t, w0, w1, w2 = pix[first], z[first], t[first], w0[first], w1[first], w2[first]
            nearer = z > zbuf[pix]
            pix, z, t = pix[nearer], z[nearer], t[nearer]
            w0, w1, w2 = w0[nearer], w1[nearer], w2[nearer]
            zbuf[pix] = z
            nbuf[pix] = w0[:, None] * normals[a[t]] + w1[:, None] * normals[b[t]] + w2[:, None] * normals[c[t]]
    hit = np.isfinite(zbuf)
    n = nbuf[hit]
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    n[n[:, 2] < 0] *= -1.0
    l_dir = np.asarray(light, dtype=np.float64)
    l_dir = l_dir / np.linalg.norm(l_dir)
    shade = 0.25 + 0.75 * np.clip(n @ l_dir, 0.0, 1.0)
    img = np.ones((width * height, 3))
    img[hit] = shade[:, None] * np.asarray(colour)[None]
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8).reshape(height, width, 3)


def write_png(path, image: np.ndarray) -> None:
    """Write an (H, W, 3) uint8 image as an 8-bit RGB PNG (deterministic bytes)."""
    img = np.ascontiguousarray(image, dtype=np.uint8)
    if img.ndim != 3 or img.shape[2] != 3:
        raise InputError(f"an image must have shape (H, W, 3), got {img.shape}")
    h, w, _ = img.shape
    raw = b"".join(b"\x00" + img[y].tobytes() for y in range(h))

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    png = (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
           + chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b""))
    from .formats import atomic_write

    with atomic_write(path) as tmp:
        Path(tmp).write_bytes(png)


def detail_figure(examples, *, frame: int, details="smooth", train_frames: Optional[Sequence[int]] = None,
                  modes: Sequence[str] = ("predicted", "static", "none"), azimuth: float = 0.0,
                  elevation: float = 0.0, size: int = 320, zoom: float = 1.0, centre=None,
                  **fit_options) -> np.ndarray:
    """Truth and the detailed predictions of ``modes`` for held-out ``frame``, side by side.

    Trains on ``train_frames`` (default: every frame but ``frame``) after rigid alignment to
    frame 0, as :func:`~sparsedeform.detail_evaluation.crossval_details` does. The truth is the
    original example (``details="smooth"``) or its high-res mesh. ``centre`` (3,) and ``zoom``
    pick the region shown.
    """
    from .details import resolve_details
    from .formats import ExampleSet, load_examples
    from .geometry import align_frames
    from .model import Model

    ex = examples if isinstance(examples, ExampleSet) else load_examples(examples)
    if not 0 <= frame < ex.n_frames:
        raise InputError(f"frame {frame} is out of range (there are {ex.n_frames})")
    aligned, transforms = align_frames(ex.vertices, 0)
    train = [f for f in range(ex.n_frames) if f != frame] if train_frames is None else sorted(set(train_frames))
    if frame in train:
        raise InputError(f"frame {frame} is a training frame; pick a held-out one")
    source = resolve_details(details, ex.n_frames)
    kw = dict(fit_options)
    if source == "smooth":
        kw["details"] = "smooth"
        truth, truth_faces = aligned[frame], ex.faces
    else:
        high = [t.apply(v) for t, v in zip(transforms, source.vertices)]
        kw["details"] = [high[f] for f in train]
        kw["detail_faces"] = [source.faces[f] for f in train]
        truth, truth_faces = high[frame], source.faces[frame]
    model = Model.fit(ExampleSet(aligned[train], ex.faces), controls=ex.controls, align=False, **kw)
    c = aligned[frame][ex.controls]
    meshes = [(truth, truth_faces)] + [(model.synthesize(c, details=True, mode=m), model.detailed_faces) for m in modes]
    rot = view_rotation(azimuth, elevation)
    lo, hi = truth.min(axis=0), truth.max(axis=0)
    mid = (lo + hi) / 2 if centre is None else np.asarray(centre, dtype=np.float64)
    half = 0.5 * float(np.max(hi - lo)) / zoom
    panels = [render(v, f, camera_from_world=rot, centre=mid, half_size=half, width=size, height=size) for v, f in meshes]
    gap = np.full((size, 4, 3), 255, dtype=np.uint8)
    row = [panels[0]]
    for p in panels[1:]:
        row += [gap, p]
    return np.concatenate(row, axis=1)


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sparsedeform.render",
                                description="Render truth | predicted | static | none details of one held-out pose.")
    p.add_argument("examples")
    p.add_argument("--frame", type=int, required=True, help="the held-out frame to show")
    p.add_argument("--details", default="smooth", help="'smooth' or high-res meshes (default: %(default)s)")
    p.add_argument("--train-frames", help="comma-separated training frames (default: all others)")
    p.add_argument("--subdivisions", type=int, default=0)
    p.add_argument("--smoothing", type=int, default=10)
    p.add_argument("--azimuth", type=float, default=0.0)
    p.add_argument("--elevation", type=float, default=0.0)
    p.add_argument("--zoom", type=float, default=1.0)
    p.add_argument("--centre", help="x,y,z of the view centre (default: the truth's bounding-box centre)")
    p.add_argument("--size", type=int, default=320, help="panel size in pixels (default: %(default)s)")
    p.add_argument("-o", "--output", required=True, help="PNG file")
    a = p.parse_args(argv)
    train = None if a.train_frames is None else [int(t) for t in a.train_frames.split(",")]
    centre = None if a.centre is None else [float(t) for t in a.centre.split(",")]
    img = detail_figure(a.examples, frame=a.frame, details=a.details, train_frames=train, azimuth=a.azimuth,
                        elevation=a.elevation, size=a.size, zoom=a.zoom, centre=centre,
                        subdivisions=a.subdivisions, smoothing=a.smoothing)
    write_png(a.output, img)
    print(f"written to {a.output} ({img.shape[1]}×{img.shape[0]} px)")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
