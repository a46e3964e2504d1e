"""Built-in demo data: a procedural, articulated human hand with fine, pose-dependent skin detail.

:func:`generate_hand` builds the data set the demo, tests, viewer and docs use: 14 example poses
of a hand at low resolution (``examples.npz``) and at high resolution with skin detail
(``details.npz``), a skeleton over 20 control vertices (``skeleton.json``), a test track of
novel poses given by their control-vertex positions (``track.npz``), and the ground-truth
meshes of that track (``truth.npz``).

Units and axes: metres; a right hand with the wrist-crease centre at the origin, ``+y`` distal
(towards the fingertips), ``+z`` dorsal (the back of the hand), ``-z`` palmar, the thumb on the
``-x`` (radial) side. The hand is 0.19 m long from the wrist crease to the middle fingertip.

The rest shape is a signed distance field (rounded palm slab, thenar and hypothenar eminences,
wrist stump, tapered capsules for the phalanges), meshed by marching cubes and relaxed by edge
flips and tangential smoothing with projection back onto the surface. Sixteen bones driven by 21
joint angles pose it by dual quaternion skinning with smooth geometric weights, flexion about
pivots palmar of the finger axes, volume-preserving joint bulges and a cupping of the palm; the
high-res poses add creases along the posed normals. :func:`lbs_fit_error` measures how far the
poses are from linear blend skinning with the true bones.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import secrets
import textwrap
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from skimage.measure import marching_cubes

from sparsedeform.errors import InputError
from sparsedeform.geometry import loop_subdivide

__all__ = ["HandData", "generate_hand", "lbs_fit_error"]


# --------------------------------------------------------------------------------------------
# Anatomy
# --------------------------------------------------------------------------------------------

def _unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _rotation(axis, angle):
    """Rodrigues rotation. axis: (3,) unit; angle: radians; returns (3, 3)."""
    x, y, z = axis
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)


@dataclass(frozen=True)
class _Digit:
    """One straight rest-pose chain of three bones (a finger, or the thumb from its CMC joint).

    joints: (3, 3) rest centres of the base joint (MCP, or CMC for the thumb) and the next two.
    tip: (3,) end of the distal bone's segment (the tip surface lies ``radii[3]`` beyond it).
    axis: (3,) unit direction of the chain; nail: (3,) unit dorsal direction, normal to axis;
    flex_axis: (3,) unit ``nail x axis``, so a positive angle about it bends towards ``-nail``.
    radii: (4,) soft-tissue radii at the three joints and the tip; bones: the three bone ids.
    pivots: (3, 3) centres of rotation of the joints (see ``_PIVOT_DEPTH``).
    """

    name: str
    joints: np.ndarray
    tip: np.ndarray
    axis: np.ndarray
    nail: np.ndarray
    flex_axis: np.ndarray
    radii: np.ndarray
    bones: tuple[int, int, int]
    pivots: np.ndarray

    @property
    def stations(self):
        """Axial coordinates (4,) of the three joints and the segment end along ``axis``."""
        return np.array([0.0, *((np.vstack([self.joints[1:], self.tip]) - self.joints[0]) @ self.axis)])


# Finger MCP centre, spread angle (deg, positive towards +x), bone lengths (proximal, middle,
# distal-to-tip-surface) and radii at MCP, PIP, DIP and tip. Proportions of an adult hand.
_FINGER_SPECS = {
    "index": ((-0.0300, 0.0930, 0.0030), -10.0, (0.0420, 0.0250, 0.0200), (0.0102, 0.0093, 0.0085, 0.0077)),
    "middle": ((-0.0098, 0.0960, 0.0030), -2.5, (0.0460, 0.0290, 0.0215), (0.0104, 0.0095, 0.0086, 0.0079)),
    "ring": ((0.0105, 0.0925, 0.0030), 6.0, (0.0430, 0.0275, 0.0210), (0.0098, 0.0090, 0.0082, 0.0075)),
    "pinky": ((0.0290, 0.0835, 0.0020), 15.0, (0.0340, 0.0200, 0.0185), (0.0087, 0.0079, 0.0072, 0.0066)),
}
# Thumb CMC centre, rest direction (yaw towards -x and pitch towards -z, deg), pronation of the
# nail about the thumb axis (deg, towards -x), lengths and radii as for the fingers.
_THUMB_SPEC = ((-0.0240, 0.0240, -0.0060), 42.0, 22.0, 45.0, (0.0460, 0.0330, 0.0290),
               (0.0125, 0.0114, 0.0104, 0.0090))

_DIGIT_NAMES = ("thumb", "index", "middle", "ring", "pinky")
_BONE_NAMES = ("palm",) + tuple(
    f"{d}_{b}" for d in _DIGIT_NAMES
    for b in (("metacarpal", "proximal", "distal") if d == "thumb" else ("proximal", "middle", "distal"))
)
# Each digit's first bone hangs from the palm, the others from the bone before them.
_BONE_PARENTS = np.array([-1] + [0 if (b - 1) % 3 == 0 else b - 1 for b in range(1, 16)], dtype=np.int64)


# Depth of each joint's centre of rotation palmar of the digit's axis, in units of the local
# radius (thumb CMC, MCP, IP; finger MCP, PIP, DIP). Real flexion axes run through the condyles,
# palmar of the centreline, so the palmar skin compresses less (skinning folds it over less)
# and the dorsal skin stretches over the knuckle.
_PIVOT_DEPTH = {"thumb": (0.0, 0.45, 0.45), "finger": (0.5, 0.45, 0.45)}


def _make_digit(name, base, axis, nail, lengths, radii, first_bone):
    joints = [np.asarray(base, dtype=np.float64)]
    for length in lengths[:2]:
        joints.append(joints[-1] + length * axis)
    joints = np.array(joints)
    radii = np.asarray(radii, dtype=np.float64)
    depth = np.array(_PIVOT_DEPTH["thumb" if name == "thumb" else "finger"])
    pivots = joints - (depth * radii[:3])[:, None] * nail
    tip = joints[-1] + (lengths[2] - radii[3]) * axis
    return _Digit(name, joints, tip, axis, nail, _unit(np.cross(nail, axis)), radii,
                  (first_bone, first_bone + 1, first_bone + 2), pivots)


def _build_digits():
    """The five rest-pose digit chains, thumb first."""
    base, yaw, pitch, pronation, lengths, radii = _THUMB_SPEC
    yaw, pitch = np.radians(yaw), np.radians(pitch)
    axis = _unit([-np.sin(yaw) * np.cos(pitch), np.cos(yaw) * np.cos(pitch), -np.sin(pitch)])
    up = _unit(np.array([0.0, 0.0, 1.0]) - axis[2] * axis)
    # Turn the nail about the thumb axis towards the radial side, as in a relaxed hand.
    nail = _rotation(axis, np.radians(pronation)) @ up
    if nail[0] > 0.0:
        nail = _rotation(axis, -np.radians(pronation)) @ up
    digits = [_make_digit("thumb", base, axis, nail, lengths, radii, 1)]
    for i, (name, (mcp, spread, lengths, radii)) in enumerate(_FINGER_SPECS.items()):
        a = np.radians(spread)
        axis = np.array([np.sin(a), np.cos(a), 0.0])
        digits.append(_make_digit(name, mcp, axis, np.array([0.0, 0.0, 1.0]), lengths, radii, 4 + 3 * i))
    return tuple(digits)


_DIGITS = _build_digits()


# --------------------------------------------------------------------------------------------
# Signed distance field of the rest hand (negative inside)
# --------------------------------------------------------------------------------------------

def _smin(a, b, k):
    """Polynomial smooth minimum: a fillet of size ``k`` where the two fields meet."""
    h = np.maximum(k - np.abs(a - b), 0.0) / k
    return np.minimum(a, b) - 0.25 * k * h * h


def _sd_round_cone(p, a, b, r1, r2):
    """Exact distance to the convex hull of two spheres (a tapered capsule); p: (N, 3)."""
    ba = b - a
    l2 = ba @ ba
    rr = r1 - r2
    a2 = l2 - rr * rr
    pa = p - a
    y = pa @ ba
    z = y - l2
    x2 = np.sum((pa * l2 - y[:, None] * ba) ** 2, axis=1)
    y2, z2 = y * y * l2, z * z * l2
    k = np.sign(rr) * rr * rr * x2
    d_end = np.sqrt(x2 + z2) / l2 - r2
    d_start = np.sqrt(x2 + y2) / l2 - r1
    d_side = (np.sqrt(x2 * a2 / l2) + y * rr) / l2 - r1
    return np.where(np.sign(z) * a2 * z2 > k, d_end, np.where(np.sign(y) * a2 * y2 < k, d_start, d_side))


def _sd_ellipsoid(p, centre, frame, radii):
    """Quilez's ellipsoid bound; frame: (3, 3) rows are the semi-axis directions."""
    q = (p - centre) @ frame.T
    k0 = np.linalg.norm(q / radii, axis=1)
    k1 = np.linalg.norm(q / radii ** 2, axis=1)
    return k0 * (k0 - 1.0) / np.maximum(k1, 1e-12)


def _sd_convex_polygon(p2, poly):
    """Exact 2D distance to a convex counter-clockwise polygon; p2: (N, 2), poly: (M, 2)."""
    e = np.roll(poly, -1, axis=0) - poly
    w = p2[:, None, :] - poly[None]
    t = np.clip(np.einsum("nmk,mk->nm", w, e) / np.sum(e * e, axis=1), 0.0, 1.0)
    dist = np.min(np.linalg.norm(w - t[..., None] * e, axis=2), axis=1)
    inside = np.all(e[:, 0] * w[..., 1] - e[:, 1] * w[..., 0] >= 0.0, axis=1)
    return np.where(inside, -dist, dist)


# Palm outline in the xy plane, inset by the palm's rounding radius.
_PALM_POLYGON = np.array([[-0.026, 0.010], [0.024, 0.010], [0.031, 0.070], [0.022, 0.086],
                          [-0.022, 0.089], [-0.033, 0.078]])
_PALM_ROUNDING = 0.009
_PALM_HALF_CORE = 0.0035


def _palm_mid_z(x):
    """z of the palm's mid-surface: the transverse metacarpal arch lowers the palm's edges."""
    return -0.003 * (x / 0.035) ** 2


def _sd_palm(p):
    """The palm: the rounded outline extruded to the palm's thickness about its arched mid-surface."""
    f2 = _sd_convex_polygon(p[:, :2], _PALM_POLYGON)
    qz = np.abs(p[:, 2] - _palm_mid_z(p[:, 0])) - _PALM_HALF_CORE
    outside = np.hypot(np.maximum(f2, 0.0), np.maximum(qz, 0.0))
    return np.minimum(np.maximum(f2, qz), 0.0) + outside - _PALM_ROUNDING


def _thenar_frame():
    """Semi-axis directions (3, 3) of the thenar eminence: along the thumb, across, and up."""
    thumb = _DIGITS[0]
    a0 = thumb.axis
    a2 = _unit(np.array([0.0, 0.0, 1.0]) - a0[2] * a0)
    return np.stack([a0, np.cross(a2, a0), a2])


_THENAR_FRAME = _thenar_frame()
_THENAR_CENTRE = _DIGITS[0].joints[0] + 0.020 * _DIGITS[0].axis + np.array([0.005, 0.0, -0.002])
_THENAR_RADII = np.array([0.027, 0.017, 0.012])


def _sd_digit(p, digit):
    """A digit: tapered capsules for the three bones with slight bumps at the two distal joints."""
    c, r = digit.joints, digit.radii
    ends = np.vstack([c, digit.tip])
    d = _sd_round_cone(p, ends[0], ends[1], r[0], r[1])
    for k in (1, 2):
        d = np.minimum(d, _sd_round_cone(p, ends[k], ends[k + 1], r[k], r[k + 1]))
        # Joints are a little wider than the shafts: the knuckle bumps.
        d = _smin(d, np.linalg.norm(p - c[k], axis=1) - 1.025 * r[k], 0.003)
    return d


def _palm_body_sdf(p):
    """Signed distance of the palm, thenar, hypothenar and wrist stump. p: (N, 3); returns (N,)."""
    palm = _sd_palm(p)
    thenar = _sd_ellipsoid(p, _THENAR_CENTRE, _THENAR_FRAME, _THENAR_RADII)
    palm = _smin(palm, thenar, 0.010)
    palm = _smin(palm, _sd_ellipsoid(p, np.array([0.027, 0.042, -0.004]), np.eye(3),
                                     np.array([0.012, 0.030, 0.011])), 0.008)
    # Wrist stump: an elliptical capsule cut off with a rounded rim.
    ws = 0.018 / 0.030
    q = p * np.array([1.0, 1.0, 1.0 / ws]) - np.array([0.0, 0.0, -0.001 / ws])
    wrist = _sd_round_cone(q, np.array([0.0, -0.040, 0.0]), np.array([0.0, 0.020, 0.0]), 0.030, 0.030) * ws
    wrist = -_smin(-wrist, p[:, 1] + 0.032, 0.006)
    return _smin(palm, wrist, 0.012)


def _hand_sdf(p):
    """Signed distance (approximately Euclidean) of the rest hand. p: (N, 3); returns (N,)."""
    palm = _palm_body_sdf(p)
    for digit in _DIGITS[1:]:
        head = digit.joints[0] + np.array([0.0, 0.0, 0.001])
        knuckle = np.linalg.norm(p - head, axis=1) - 1.04 * digit.radii[0]
        palm = _smin(palm, knuckle, 0.006)
    # Digits blend with the palm but hardly with each other, so no webbing grows between them.
    fingers = _sd_digit(p, _DIGITS[0])
    for digit in _DIGITS[1:]:
        fingers = _smin(fingers, _sd_digit(p, digit), 0.0015)
    return _smin(palm, fingers, 0.007)


def _hand_sdf_gradient(p, step=1e-5):
    """Central-difference gradient of :func:`_hand_sdf`. p: (N, 3); returns (N, 3)."""
    offsets = np.vstack([np.eye(3), -np.eye(3)]) * step
    values = _hand_sdf((p[None] + offsets[:, None]).reshape(-1, 3)).reshape(6, -1)
    return (values[:3] - values[3:]).T / (2.0 * step)


# --------------------------------------------------------------------------------------------
# Triangle-mesh utilities
# --------------------------------------------------------------------------------------------

def _unique_edges(faces):
    """Sorted unique edges (E, 2) of a triangle list (T, 3)."""
    e = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    return np.unique(e, axis=0)


def _triangle_angles(vertices, faces):
    """Interior angles (T, 3) in radians, at corners 0, 1, 2."""
    tri = vertices[faces]
    angles = np.empty(faces.shape, dtype=np.float64)
    for k in range(3):
        u = tri[:, (k + 1) % 3] - tri[:, k]
        w = tri[:, (k + 2) % 3] - tri[:, k]
        cos = np.sum(u * w, axis=1) / (np.linalg.norm(u, axis=1) * np.linalg.norm(w, axis=1))
        angles[:, k] = np.arccos(np.clip(cos, -1.0, 1.0))
    return angles


def _signed_volume(vertices, faces):
    """Enclosed volume; positive when the faces are oriented outwards."""
    tri = vertices[faces]
    return float(np.sum(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2]))) / 6.0)


def _largest_component(vertices, faces):
    """Keep the largest edge-connected component and drop unreferenced vertices."""
    n = len(vertices)
    e = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    graph = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    counts = np.bincount(label[faces[:, 0]])
    faces = faces[label[faces[:, 0]] == np.argmax(counts)]
    used = np.unique(faces)
    remap = np.full(n, -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return vertices[used], remap[faces]


def _half_edge_pairs(faces, n_vertices):
    """Pair the two half-edges of every edge of a closed, consistently oriented mesh.

    Returns (t1, k1, t2, k2): (E,) faces and corners such that edge ``faces[t, k] ->
    faces[t, (k + 1) % 3]`` of ``t1`` is the reverse of that of ``t2``.
    """
    src = faces.reshape(-1)
    dst = faces[:, [1, 2, 0]].reshape(-1)
    key = np.minimum(src, dst).astype(np.int64) * n_vertices + np.maximum(src, dst)
    order = np.argsort(key, kind="stable")
    first, second = order[0::2], order[1::2]
    if len(order) % 2 or np.any(key[first] != key[second]) or np.any(src[first] != dst[second]):
        raise AssertionError("mesh is not a closed, consistently oriented 2-manifold")
    return first // 3, first % 3, second // 3, second % 3


def _delaunay_flips(vertices, faces, max_rounds=30, max_dihedral_deg=35.0):
    """Flip edges whose opposite angles sum past pi (the Delaunay criterion), keeping the surface.

    Flips across creases sharper than ``max_dihedral_deg``, flips that would duplicate an edge
    and flips that would leave a vertex of valence below three are refused, so the mesh stays
    a closed 2-manifold with the same shape.
    """
    faces = faces.copy()
    n = len(vertices)
    cos_limit = np.cos(np.radians(max_dihedral_deg))
    for _ in range(max_rounds):
        t1, k1, t2, k2 = _half_edge_pairs(faces, n)
        a, b = faces[t1, k1], faces[t1, (k1 + 1) % 3]
        c, d = faces[t1, (k1 + 2) % 3], faces[t2, (k2 + 2) % 3]
        pa, pb, pc, pd = vertices[a], vertices[b], vertices[c], vertices[d]

        def angle(p, q, apex):
            u, w = p - apex, q - apex
            cos = np.sum(u * w, axis=1) / (np.linalg.norm(u, axis=1) * np.linalg.norm(w, axis=1))
            return np.arccos(np.clip(cos, -1.0, 1.0))

        excess = angle(pa, pb, pc) + angle(pa, pb, pd) - np.pi
        n1 = _unit(np.cross(pb - pa, pc - pa))
        n2 = _unit(np.cross(pa - pb, pd - pb))
        cand = np.flatnonzero((excess > 1e-6) & (np.sum(n1 * n2, axis=1) > cos_limit))
        if len(cand) == 0:
            break
        cand = cand[np.argsort(-excess[cand], kind="stable")]
        edges = _unique_edges(faces)
        existing = set((edges[:, 0] * n + edges[:, 1]).tolist())
        valence = np.bincount(edges.ravel(), minlength=n).tolist()
        used = np.zeros(len(faces), dtype=bool)
        flipped = 0
        for fa, fb, va, vb, vc, vd in zip(t1[cand].tolist(), t2[cand].tolist(), a[cand].tolist(),
                                          b[cand].tolist(), c[cand].tolist(), d[cand].tolist()):
            if used[fa] or used[fb] or valence[va] <= 3 or valence[vb] <= 3:
                continue
            key = min(vc, vd) * n + max(vc, vd)
            if key in existing:
                continue
            existing.discard(min(va, vb) * n + max(va, vb))
            existing.add(key)
            valence[va] -= 1
            valence[vb] -= 1
            valence[vc] += 1
            valence[vd] += 1
            faces[fa] = (va, vd, vc)
            faces[fb] = (vd, vb, vc)
            used[fa] = used[fb] = True
            flipped += 1
        if flipped == 0:
            break
    return faces


def _tangential_smooth(vertices, faces, step):
    """Move each vertex towards the area-weighted centroid of its triangles, within its tangent plane."""
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.linalg.norm(fn, axis=1)
    centroid = tri.mean(axis=1) * area[:, None]
    num = np.zeros_like(vertices)
    den = np.zeros(len(vertices))
    normal = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(num, faces[:, k], centroid)
        np.add.at(den, faces[:, k], area)
        np.add.at(normal, faces[:, k], fn)
    normal = _unit(normal)
    delta = num / den[:, None] - vertices
    delta -= np.sum(delta * normal, axis=1, keepdims=True) * normal
    return vertices + step * delta


def _project_to_surface(vertices, steps=2):
    """Newton steps along the SDF gradient onto the zero level set of the rest hand."""
    for _ in range(steps):
        g = _hand_sdf_gradient(vertices)
        vertices = vertices - (_hand_sdf(vertices) / np.sum(g * g, axis=1))[:, None] * g
    return vertices


_GRID_SPACING = {"default": 0.0023, "small": 0.0048}
_RELAX_ITERATIONS = 8


def _rest_mesh(spacing):
    """The rest hand as a closed genus-0 mesh with well-shaped triangles.

    Marching cubes of the SDF, then alternating Delaunay edge flips and tangential smoothing
    with Newton projection back onto the zero level set. Returns vertices (V, 3) float64 and
    outward-oriented faces (T, 3) int64.
    """
    ends = np.vstack([np.vstack([d.joints, d.tip]) for d in _DIGITS])
    lo, hi = ends.min(axis=0) - 0.02, ends.max(axis=0) + 0.02
    lo[1] = -0.04  # the wrist stump ends at y = -0.032
    shape = np.ceil((hi - lo) / spacing).astype(int) + 1
    axes = [lo[i] + spacing * np.arange(shape[i]) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    chunks = np.array_split(grid, max(1, len(grid) // 100_000))
    volume = np.concatenate([_hand_sdf(chunk) for chunk in chunks])
    # Values snapped away from zero keep iso-vertices off the grid nodes: no near-zero-area
    # triangles for the relaxation to untangle.
    eps = 0.1 * spacing
    volume = np.where(np.abs(volume) < eps, np.where(volume < 0.0, -eps, eps), volume).reshape(shape)
    vertices, faces, _, _ = marching_cubes(volume, 0.0, spacing=(spacing,) * 3, allow_degenerate=False)
    vertices, faces = vertices + lo, faces.astype(np.int64)
    if _signed_volume(vertices, faces) < 0.0:
        faces = faces[:, ::-1].copy()
    vertices, faces = _largest_component(vertices, faces)
    for _ in range(_RELAX_ITERATIONS):
        faces = _delaunay_flips(vertices, faces)
        vertices = _project_to_surface(_tangential_smooth(vertices, faces, 0.7))
    faces = _delaunay_flips(vertices, faces)
    _half_edge_pairs(faces, len(vertices))
    euler = len(vertices) - len(_unique_edges(faces)) + len(faces)
    if euler != 2:
        raise AssertionError(f"rest mesh has Euler characteristic {euler}, expected a sphere (2)")
    return vertices, faces


# --------------------------------------------------------------------------------------------
# Pose model: joint angles -> bone transforms -> dual quaternion skinning + joint bulges
# --------------------------------------------------------------------------------------------

_THUMB_DOFS = ("cmc_flex", "cmc_abd", "cmc_twist", "mcp_flex", "ip_flex")
_FINGER_DOFS = ("mcp_flex", "mcp_abd", "pip_flex", "dip_flex")
_DOF_NAMES = tuple(f"thumb_{d}" for d in _THUMB_DOFS) + tuple(
    f"{f}_{d}" for f in _FINGER_SPECS for d in _FINGER_DOFS)
_DOF_LIMITS = np.radians(np.array(
    [(-15, 35), (-15, 50), (-10, 40), (0, 60), (-5, 80)] + [(0, 90), (-15, 15), (0, 105), (0, 80)] * 4,
    dtype=np.float64))
# Positive abduction spreads a finger away from the hand's midline (the middle finger: radially).
_ABDUCTION_SIGN = {"index": 1.0, "middle": 1.0, "ring": -1.0, "pinky": -1.0}
_Z = np.array([0.0, 0.0, 1.0])


def _dof(name):
    return _DOF_NAMES.index(name)


# Palm cupping: in a grip the ulnar metacarpals fold towards the palm and the palm hollows. The
# palm's skin turns about the y axis (along the palm, through the wrist centre) by an angle that
# grows from the middle metacarpal to the ulnar edge and fades towards the wrist; the ring and
# pinky chains ride on it rigidly from their MCP joints.
_CUP_MAX = np.radians(14.0)
_Y = np.array([0.0, 1.0, 0.0])


def _cupping(angles):
    """Cupping drive in [0, 1]: the ring and pinky MCP flexion and the thumb's opposition."""
    fingers = 0.5 * (angles[_dof("ring_mcp_flex")] + angles[_dof("pinky_mcp_flex")]) / (0.5 * np.pi)
    thumb = max(angles[_dof("thumb_cmc_flex")], 0.0) / _DOF_LIMITS[0, 1]
    return float(np.clip(0.7 * fingers + 0.3 * thumb, 0.0, 1.0))


def _cupping_angles(points, cup):
    """Per-point turn (N,) of the palm's skin about the cupping axis for drive ``cup``."""
    across = _smootherstep((points[:, 0] - 0.02) / 0.022)
    along = _smootherstep((points[:, 1] - 0.045) / 0.035)
    return _CUP_MAX * cup * across * along


def _cupping_transform(angle):
    """Rigid turn (4, 4) about the cupping axis."""
    t = np.eye(4)
    t[:3, :3] = _rotation(_Y, angle)
    return t


def _joint_rotations(angles):
    """Per digit, the three rest-frame joint rotations (3, 3) for joint angles (D,) in radians."""
    out = []
    for i, digit in enumerate(_DIGITS):
        if i == 0:
            flex, abd, twist, mcp, ip = angles[:5]
            base = (_rotation(-_Z, flex) @ _rotation(_unit(np.cross(_Z, digit.axis)), abd)
                    @ _rotation(digit.axis, twist))
            out.append((base, _rotation(digit.flex_axis, mcp), _rotation(digit.flex_axis, ip)))
        else:
            mcp, abd, pip, dip = angles[5 + 4 * (i - 1): 9 + 4 * (i - 1)]
            base = _rotation(_ABDUCTION_SIGN[digit.name] * _Z, abd) @ _rotation(digit.flex_axis, mcp)
            out.append((base, _rotation(digit.flex_axis, pip), _rotation(digit.flex_axis, dip)))
    return out


def _bone_transforms(angles):
    """Rest-to-pose rigid transforms (B, 4, 4) of the 16 bones.

    The palm bone stays the identity; each digit's chain starts from the palm's cupping turn at
    its base joint (the identity but for the ring and pinky).
    """
    transforms = np.tile(np.eye(4), (len(_BONE_NAMES), 1, 1))
    cup = _cupping(angles)
    for digit, rotations in zip(_DIGITS, _joint_rotations(angles)):
        chain = _cupping_transform(_cupping_angles(digit.joints[:1], cup)[0])
        for k, rot in enumerate(rotations):
            local = np.eye(4)
            local[:3, :3] = rot
            local[:3, 3] = digit.pivots[k] - rot @ digit.pivots[k]
            chain = chain @ local
            transforms[digit.bones[k]] = chain
    return transforms


def _smootherstep(u):
    """C2 step from 0 (u <= -1) to 1 (u >= 1)."""
    t = np.clip(0.5 * (u + 1.0), 0.0, 1.0)
    return t * t * t * (t * (6.0 * t - 15.0) + 10.0)


def _point_segment_distance(p, a, b):
    """Distance (N,) from points (N, 3) to the segment [a, b]."""
    ab = b - a
    t = np.clip((p - a) @ ab / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(p - a - t[:, None] * ab, axis=1)


# Finger segments reach this far back through the palm, so every palm point has a nearest digit.
_MEMBERSHIP_BACK = 0.09
# Powers of the inverse-distance partition: sharp between fingers so one hardly drags its
# neighbour, soft for the thumb so the wide first web space stretches smoothly. The thumb's
# share also fades out between these distances from its axis, so it never reaches the palm's
# centre.
_FINGER_MEMBERSHIP_POWER = 16.0
_THUMB_MEMBERSHIP_POWER = 3.0
_THUMB_REACH = (0.018, 0.034)


def _digit_membership(points):
    """Soft partition (N, 5) of rest points among the digits, by inverse distance to their axes."""
    dist = np.empty((len(points), len(_DIGITS)))
    for i, digit in enumerate(_DIGITS):
        back = 0.0 if i == 0 else _MEMBERSHIP_BACK
        start = digit.joints[0] - back * digit.axis
        dist[:, i] = np.maximum(_point_segment_distance(points, start, digit.tip), 1e-6)
    logits = -_FINGER_MEMBERSHIP_POWER * np.log(dist[:, 1:])
    logits -= logits.max(axis=1, keepdims=True)
    fingers = np.exp(logits)
    fingers /= fingers.sum(axis=1, keepdims=True)
    nearest_finger = np.exp(np.sum(fingers * np.log(dist[:, 1:]), axis=1))
    near, far = _THUMB_REACH
    thumb = (1.0 - _smootherstep((2.0 * dist[:, 0] - near - far) / (far - near))) / (
        1.0 + (dist[:, 0] / nearest_finger) ** _THUMB_MEMBERSHIP_POWER)
    return np.column_stack([thumb, (1.0 - thumb)[:, None] * fingers])


def _transition_half_widths(digit):
    """Half-widths (3,) of the weight transition across each joint of a digit.

    Wide, so a flexed joint bends over a length of skin rather than folding it; capped so the
    transitions at the two ends of the middle bone never overlap.
    """
    base = 0.014 if digit.name == "thumb" else 0.020
    half_middle = 0.5 * (digit.stations[2] - digit.stations[1])
    return np.array([base, min(1.4 * digit.radii[1], half_middle), min(1.3 * digit.radii[2], half_middle)])


def _skinning_weights(points, membership):
    """Smooth skinning weights (N, B) of rest points: a C2 blend across every joint of each digit.

    Each digit's chain weights telescope (palm, then its three bones along the axis) and are
    mixed by the digit membership, so the weights are non-negative and sum to one.
    """
    weights = np.zeros((len(points), len(_BONE_NAMES)))
    for i, digit in enumerate(_DIGITS):
        s = (points - digit.joints[0]) @ digit.axis
        widths = _transition_half_widths(digit)
        steps = [_smootherstep((s - st) / hw) for st, hw in zip(digit.stations[:3], widths)]
        m = membership[:, i]
        weights[:, 0] += m * (1.0 - steps[0])
        for k in range(3):
            weights[:, digit.bones[k]] += m * (steps[k] - (steps[k + 1] if k < 2 else 0.0))
    return weights


# Palmar swelling of a fully flexed joint, as a fraction of the local radius, and the peak
# swelling (m) of the thenar eminence as the thumb opposes.
_BULGE = 0.22
_THENAR_BULGE = 0.003


def _joint_fields(points, membership):
    """Rest-space displacements of the joints at unit drive (see :func:`_bulge_drives`).

    Returns ``(bulge, thin)``, each (15, N, 3): field ``3 i + k`` belongs to joint ``k`` of digit
    ``i``. ``bulge`` swells the flexion (palmar) side, as compressed tissue does; ``thin`` draws
    in the stretched dorsal side over the whole bending zone, at unit strength (its strength per
    joint comes from :func:`_calibrate_thinning`). The thumb's CMC field (0) is the thenar
    eminence swelling as the thumb opposes, with no thinning.
    """
    bulge = np.zeros((3 * len(_DIGITS), len(points), 3))
    thin = np.zeros_like(bulge)
    for i, digit in enumerate(_DIGITS):
        widths = _transition_half_widths(digit)
        for k in range(3):
            if i == 0 and k == 0:
                q = (points - _THENAR_CENTRE) @ _THENAR_FRAME.T / _THENAR_RADII
                out = _unit(points - _THENAR_CENTRE)
                palmar = np.clip(-out[:, 2] + 0.3, 0.0, 1.0)
                bulge[0] = (_THENAR_BULGE * np.exp(-np.sum(q * q, axis=1)) * palmar)[:, None] * out
                continue
            r = digit.radii[k]
            v = points - digit.joints[k]
            s = v @ digit.axis
            rho = v - s[:, None] * digit.axis
            rho_hat = rho / np.maximum(np.linalg.norm(rho, axis=1, keepdims=True), 1e-9)
            cos_phi = rho_hat @ digit.nail
            m = r * membership[:, i]
            swell = m * _BULGE * np.exp(-(s / (0.6 * widths[k])) ** 2) * np.maximum(-cos_phi, 0.0) ** 1.5
            draw = -m * np.exp(-(s / widths[k]) ** 2) * (0.5 + 0.5 * cos_phi) ** 1.5
            bulge[3 * i + k] = swell[:, None] * rho_hat
            thin[3 * i + k] = draw[:, None] * rho_hat
    return bulge, thin


def _calibrate_thinning(vertices, faces):
    """Per-joint thinning strengths (15,) that keep the volume of a joint flexed to its limit.

    Flexing about a pivot palmar of the axis lengthens the digit's centreline, and the palmar
    bulge adds tissue: the dorsal side draws in by just enough to conserve the mesh volume.
    """
    membership = _digit_membership(vertices)
    weights = _skinning_weights(vertices, membership)
    pivot = np.argmax(weights, axis=1)
    bulge, thin = _joint_fields(vertices, membership)
    rest_volume = _signed_volume(vertices, faces)
    no_turn = np.zeros(len(vertices))
    strengths = np.zeros(len(bulge))
    for j in range(1, len(bulge)):
        angles = np.zeros(len(_DOF_NAMES))
        dof = _joint_dof(j)
        angles[dof] = _DOF_LIMITS[dof, 1]
        drive = _bulge_drives(angles)[j]
        transforms = _bone_transforms(angles)
        swollen = vertices + drive * bulge[j]
        posed = _dual_quaternion_skinning(swollen, weights, pivot, transforms, no_turn)
        drawn = _dual_quaternion_skinning(swollen + drive * thin[j], weights, pivot, transforms, no_turn)
        gained = _signed_volume(posed, faces) - rest_volume
        per_unit = _signed_volume(posed, faces) - _signed_volume(drawn, faces)
        strengths[j] = max(gained / per_unit, 0.0)
    return strengths


def _joint_dof(j):
    """The flexion angle index driving joint field ``j`` (1..14; 0 is the thenar)."""
    i, k = divmod(j, 3)
    if i == 0:
        return _dof(("thumb_mcp_flex", "thumb_ip_flex")[k - 1])
    return _dof(f"{_DIGITS[i].name}_{('mcp', 'pip', 'dip')[k]}_flex")


def _bulge_drives(angles):
    """Drive (15,) of each bulge field: flexion over 90 degrees; the thenar's: opposition."""
    drives = np.zeros(3 * len(_DIGITS))
    flex, abd = angles[_dof("thumb_cmc_flex")], angles[_dof("thumb_cmc_abd")]
    drives[0] = 0.5 * (max(flex, 0.0) / _DOF_LIMITS[0, 1] + max(abd, 0.0) / _DOF_LIMITS[1, 1])
    drives[1] = angles[_dof("thumb_mcp_flex")]
    drives[2] = angles[_dof("thumb_ip_flex")]
    for i, name in enumerate(_FINGER_SPECS, start=1):
        drives[3 * i: 3 * i + 3] = [angles[_dof(f"{name}_{j}_flex")] for j in ("mcp", "pip", "dip")]
    drives[1:] = np.maximum(drives[1:], 0.0) / (0.5 * np.pi)
    return drives


def _quaternions(rotations):
    """Unit quaternions (N, 4) as (w, x, y, z) of rotation matrices (N, 3, 3)."""
    m = rotations
    tr = np.trace(m, axis1=1, axis2=2)
    cand = np.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=1)
    best = np.argmax(cand, axis=1)
    q = np.empty((len(m), 4))
    # Shepperd's method: divide by the largest component for accuracy.
    for c in range(4):
        sel = best == c
        r = m[sel]
        if c == 0:
            w = 0.5 * np.sqrt(1.0 + tr[sel])
            q[sel] = np.stack([w, (r[:, 2, 1] - r[:, 1, 2]) / (4 * w), (r[:, 0, 2] - r[:, 2, 0]) / (4 * w),
                               (r[:, 1, 0] - r[:, 0, 1]) / (4 * w)], axis=1)
        else:
            i, j, k = c - 1, c % 3, (c + 1) % 3
            big = 0.5 * np.sqrt(1.0 + r[:, i, i] - r[:, j, j] - r[:, k, k])
            comp = np.empty((sel.sum(), 4))
            comp[:, 0] = (r[:, k, j] - r[:, j, k]) / (4 * big)
            comp[:, 1 + i] = big
            comp[:, 1 + j] = (r[:, j, i] + r[:, i, j]) / (4 * big)
            comp[:, 1 + k] = (r[:, k, i] + r[:, i, k]) / (4 * big)
            q[sel] = comp
    return q


def _quat_mul(a, b):
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def _rotate(q, v):
    """Rotate vectors v (N, 3) by unit quaternions q (N, 4) without forming matrices."""
    u = q[:, 1:]
    c = np.cross(u, v)
    return v + 2.0 * (q[:, :1] * c + np.cross(u, c))


def _dual_quaternion_skinning(points, weights, pivot, transforms, palm_turn):
    """Dual quaternion skinning (Kavan et al. 2007) with a per-point palm transform.

    points: (N, 3) rest positions; weights: (N, B); pivot: (N,) each point's dominant bone;
    transforms: (B, 4, 4) rigid; palm_turn: (N,) the cupping turn (radians, about the y axis
    through the origin) that replaces bone 0's transform at each point. Returns (N, 3).
    """
    real = _quaternions(transforms[:, :3, :3])
    t = np.concatenate([np.zeros((len(transforms), 1)), transforms[:, :3, 3]], axis=1)
    dual = 0.5 * _quat_mul(t, real)
    # Antipodal quaternions are the same rotation: take each bone's on the hemisphere of the
    # point's dominant bone so the blend follows the short way round.
    signed = weights * np.where(real @ real.T < 0.0, -1.0, 1.0)[pivot]
    br = signed[:, 1:] @ real[1:]
    bd = signed[:, 1:] @ dual[1:]
    # The palm's turn is a pure rotation about an axis through the origin: no dual part.
    br[:, 0] += signed[:, 0] * np.cos(0.5 * palm_turn)
    br[:, 2] += signed[:, 0] * np.sin(0.5 * palm_turn)
    norm = np.linalg.norm(br, axis=1, keepdims=True)
    br, bd = br / norm, bd / norm
    trans = 2.0 * _quat_mul(bd, br * np.array([1.0, -1.0, -1.0, -1.0]))[:, 1:]
    return _rotate(br, points) + trans


def _apply_transform(transform, points):
    return points @ transform[:3, :3].T + transform[:3, 3]


def _penetration(angles):
    """Largest soft-tissue interpenetration depth (m) of a pose, from capsules round the bones.

    Checks every pair of bones on different digits, each digit's distal bone against its
    proximal bone, and the distal bones against the (fixed) palm.
    """
    transforms = _bone_transforms(angles)
    t = np.linspace(0.0, 1.0, 7)[:, None]
    samples, radii = {}, {}
    for digit in _DIGITS:
        ends = np.vstack([digit.joints, digit.tip])
        for k, bone in enumerate(digit.bones):
            axis = ends[k] + t * (ends[k + 1] - ends[k])
            samples[bone] = _apply_transform(transforms[bone], axis)
            radii[bone] = 0.9 * (digit.radii[k] + t[:, 0] * (digit.radii[k + 1] - digit.radii[k]))
    pairs = [(a, b) for i, da in enumerate(_DIGITS) for db in _DIGITS[i + 1:]
             for a in da.bones for b in db.bones]
    pairs += [(d.bones[2], d.bones[0]) for d in _DIGITS]
    depth = 0.0
    for a, b in pairs:
        centres = np.linalg.norm(samples[a][:, None] - samples[b][None], axis=2)
        gap = centres - radii[a][:, None] - radii[b][None]
        depth = max(depth, -float(gap.min()))
    # The thumb's proximal bone rests against the thenar eminence, so only its distal one counts.
    for bone in [_DIGITS[0].bones[2]] + [b for d in _DIGITS[1:] for b in d.bones[1:]]:
        depth = max(depth, float(np.max(radii[bone] - _palm_body_sdf(samples[bone]))))
    return depth


# --------------------------------------------------------------------------------------------
# Fine detail (high resolution only): creases along the vertex normals
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class _DetailDrive:
    """How one detail field's depth follows the pose.

    kind: ``"crease"`` deepens with flexion from ``rest`` to ``peak``; ``"fold"`` (the skin
    bunched between creases) rises with flexion to ``-peak``; ``"wrinkle"`` is ``peak`` when
    extended and flattens as the joint flexes. The drive ``t`` in [0, 1] is the mean of
    ``angle / scale`` (clipped) over ``dofs``.
    """

    kind: str
    dofs: tuple[int, ...]
    scales: tuple[float, ...]
    rest: float
    peak: float

    def depth(self, angles):
        t = np.mean([np.clip(angles[d] / s, 0.0, 1.0) for d, s in zip(self.dofs, self.scales)])
        if self.kind == "crease":
            return self.rest + (self.peak - self.rest) * t ** 1.2
        if self.kind == "fold":
            return -self.peak * t ** 1.5
        return self.peak * (1.0 - t) ** 2


def _digit_cylinder(points, digit, k):
    """Axial coordinate (N,) from joint ``k`` and angle (N,) round the axis from the dorsal midline."""
    v = points - digit.joints[k]
    s = v @ digit.axis
    return s, np.arctan2(v @ digit.flex_axis, v @ digit.nail)


def _palm_line_curves(rng):
    """Heart, head and life lines as dense polylines (M, 2) in the palm's xy plane."""
    controls = {
        "heart": [(0.041, 0.066), (0.024, 0.073), (0.006, 0.079), (-0.008, 0.085), (-0.017, 0.091)],
        "head": [(-0.037, 0.071), (-0.022, 0.064), (-0.004, 0.057), (0.012, 0.051), (0.026, 0.045)],
        "life": [(-0.036, 0.069), (-0.022, 0.060), (-0.014, 0.046), (-0.011, 0.031), (-0.011, 0.013)],
    }
    curves = {}
    for name, pts in controls.items():
        pts = np.asarray(pts) + rng.normal(0.0, 0.0008, size=(len(pts), 2))
        # Catmull-Rom through the jittered control points.
        padded = np.vstack([2 * pts[0] - pts[1], pts, 2 * pts[-1] - pts[-2]])
        u = np.linspace(0.0, 1.0, 24, endpoint=False)[:, None]
        segs = []
        for i in range(1, len(padded) - 2):
            p0, p1, p2, p3 = padded[i - 1:i + 3]
            segs.append(0.5 * (2 * p1 + (p2 - p0) * u + (2 * p0 - 5 * p1 + 4 * p2 - p3) * u ** 2
                               + (3 * p1 - p0 - 3 * p2 + p3) * u ** 3))
        curves[name] = np.vstack(segs + [pts[-1:]])
    return curves


def _polyline_distance(p2, line):
    """Distance (N,) from 2D points to a polyline (M, 2), and the nearest arc-length fraction (N,)."""
    a, b = line[:-1], line[1:]
    ab = b - a
    seg_len = np.linalg.norm(ab, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    best = np.full(len(p2), np.inf)
    frac = np.zeros(len(p2))
    for i in range(len(a)):
        t = np.clip((p2 - a[i]) @ ab[i] / (seg_len[i] ** 2), 0.0, 1.0)
        d = np.linalg.norm(p2 - a[i] - t[:, None] * ab[i], axis=1)
        closer = d < best
        best[closer] = d[closer]
        frac[closer] = (cum[i] + t[closer] * seg_len[i]) / cum[-1]
    return best, frac


# Per joint (thumb CMC, MCP, IP; finger MCP, PIP, DIP): the number of palmar flexion creases,
# of dorsal knuckle wrinkles, and the wrinkles' depth (m) on the extended joint.
_PALMAR_LINES = {"thumb": (0, 2, 2), "finger": (2, 3, 2)}
_DORSAL_LINES = {"thumb": (0, 3, 3), "finger": (2, 4, 3)}
_WRINKLE_PEAK = {"thumb": (0.0, 0.0002, 0.0003), "finger": (0.0002, 0.00035, 0.00025)}


def _detail_fields(points, membership, weights, width, rng):
    """Rest-space crease depth fields (G, N) at unit amplitude, and how each follows the pose.

    width: the crease half-width (m), tied to the high-res edge length so the grooves stay
    resolved. Per-line depth, extent, tilt and waviness are drawn from ``rng``.
    """
    fields, drives = [], []
    for i, digit in enumerate(_DIGITS):
        m = membership[:, i]
        kind = "thumb" if i == 0 else "finger"
        for k in range(3):
            if i == 0 and k == 0:
                continue  # the thumb's CMC crease is the life line on the palm
            r = digit.radii[k]
            s, psi = _digit_cylinder(points, digit, k)
            dof = _joint_dof(3 * i + k)
            scale = _DOF_LIMITS[dof, 1]
            # Palmar flexion creases: parallel grooves across the palmar side. The MCP's lies at
            # the base of the finger, where it leaves the palm, the others at the joint.
            n_lines = _PALMAR_LINES[kind][k]
            centre = 0.4 * digit.stations[1] if (k == 0 and i) else -0.1 * r
            spacing = 2.2 * width
            palmar = -np.cos(psi)
            grooves = np.zeros(len(points))
            folds = np.zeros(len(points))
            for j in range(n_lines):
                offset = (j - 0.5 * (n_lines - 1)) * spacing
                wave = 0.3 * width * np.sin(2.0 * psi + rng.uniform(0, 2 * np.pi))
                tilt = rng.uniform(-0.06, 0.06) * r * np.sin(psi)
                u = s - centre - offset - wave - tilt
                window = _smootherstep((palmar - rng.uniform(0.15, 0.35)) / 0.4)
                grooves += rng.uniform(0.7, 1.0) * window * np.exp(-(u / width) ** 2)
            for j in range(n_lines + 1):
                u = s - centre - (j - 0.5 * n_lines) * spacing
                folds += _smootherstep((palmar - 0.25) / 0.4) * np.exp(-(u / (0.8 * width)) ** 2)
            fields += [m * grooves, m * folds]
            drives += [_DetailDrive("crease", (dof,), (scale,), 0.00015, 0.0009),
                       _DetailDrive("fold", (dof,), (scale,), 0.0, 0.0003)]
            # Dorsal knuckle wrinkles: arcs over the joint that show on the extended finger.
            n_lines = _DORSAL_LINES[kind][k]
            peak = _WRINKLE_PEAK[kind][k]
            centre = 0.15 * r if k == 0 else 0.0
            dorsal = np.cos(psi)
            wrinkles = np.zeros(len(points))
            for j in range(n_lines):
                offset = (j - 0.5 * (n_lines - 1)) * 2.0 * width
                bend = rng.uniform(0.08, 0.16) * r * psi ** 2
                u = s - centre - offset + bend - 0.25 * width * np.sin(3.0 * psi + rng.uniform(0, 2 * np.pi))
                window = _smootherstep((dorsal - rng.uniform(0.2, 0.4)) / 0.35)
                wrinkles += rng.uniform(0.6, 1.0) * window * np.exp(-(u / (0.8 * width)) ** 2)
            fields.append(m * wrinkles)
            drives.append(_DetailDrive("wrinkle", (dof,), (scale,), 0.0, peak))
    # Palm lines on the palmar surface of the palm and thenar eminence.
    below_mid = _palm_mid_z(points[:, 0]) - points[:, 2]
    on_palm = _smootherstep((below_mid - 0.0085) / 0.0025) * (weights[:, 0] + weights[:, _DIGITS[0].bones[0]])
    mcp = {f: _dof(f"{f}_mcp_flex") for f in _FINGER_SPECS}
    quarter_turn = 0.5 * np.pi
    line_drives = {
        "heart": _DetailDrive("crease", (mcp["middle"], mcp["ring"], mcp["pinky"]), (quarter_turn,) * 3,
                              0.00025, 0.001),
        "head": _DetailDrive("crease", (mcp["index"], mcp["middle"]), (quarter_turn,) * 2, 0.00025, 0.001),
        "life": _DetailDrive("crease", (_dof("thumb_cmc_flex"), _dof("thumb_cmc_abd")),
                             (_DOF_LIMITS[0, 1], _DOF_LIMITS[1, 1]), 0.00025, 0.001),
    }
    for name, curve in _palm_line_curves(rng).items():
        dist, frac = _polyline_distance(points[:, :2], curve)
        taper = np.sin(np.pi * np.clip(frac, 0.0, 1.0)) ** 0.5
        fields.append(on_palm * taper * np.exp(-(dist / (1.2 * width)) ** 2))
        drives.append(line_drives[name])
    return np.array(fields), drives


# --------------------------------------------------------------------------------------------
# Example poses and the test track
# --------------------------------------------------------------------------------------------

def _curl(values, names=tuple(_FINGER_SPECS)):
    return {f"{n}_{j}": v for n in names for j, v in zip(("mcp_flex", "pip_flex", "dip_flex"), values)}


def _thumb(*values):
    return {f"thumb_{d}": v for d, v in zip(_THUMB_DOFS, values)}


# Joint angles in degrees (unlisted ones are 0). The thumb angles of the contact poses (fist,
# point, pinch, thumb to ring fingertip) were solved for thumb-pad contact without
# interpenetration of the bone capsules.
_EXAMPLE_POSES = {
    "rest": {},
    "fist": {**_curl((85, 100, 60)), **_thumb(1.7, 14.0, -10.0, 53.7, 21.5)},
    "half_curl": {**_curl((45, 50, 30)), **_thumb(15, 10, 10, 20, 20)},
    "point": {**_curl((85, 100, 60), ("middle", "ring", "pinky")), **_thumb(7.6, 10.8, -10.0, 60.0, 2.1)},
    "pinch": {**_curl((50, 60, 20), ("index",)), **_curl((15, 20, 10), ("middle", "ring", "pinky")),
              **_thumb(4.9, 3.1, -10.0, 45.0, -5.0)},
    "spread": {"index_mcp_abd": 15, "middle_mcp_abd": 6, "ring_mcp_abd": 12, "pinky_mcp_abd": 15,
               **_thumb(-15, -10, 0, 0, -5)},
    "thumb_opposed": {**_curl((15, 20, 10), ("middle",)), **_curl((60, 65, 30), ("ring",)),
                      **_curl((35, 40, 20), ("pinky",)), **_thumb(22.9, 3.5, -10.0, 59.9, 6.1)},
    "index_curl": _curl((80, 100, 65), ("index",)),
    "middle_curl": _curl((80, 100, 65), ("middle",)),
    "ring_curl": {**_curl((80, 100, 65), ("ring",)), **_curl((20, 25, 10), ("middle", "pinky"))},
    "pinky_curl": {**_curl((85, 100, 65), ("pinky",)), **_curl((20, 25, 10), ("ring",))},
    "hook": {**_curl((0, 95, 70)), **_thumb(5, 5, 5, 10, 10)},
    "table_top": {**_curl((85, 0, 0)), **_thumb(10, 30, 10, 10, 0)},
    "thumb_tuck": _thumb(25, 5, 10, 60, 75),
}
_EXAMPLE_JITTER_DEG = 1.5


def _example_angles(rng):
    """Joint angles (14, D) in radians; every pose but the rest gets a small seeded jitter."""
    out = np.zeros((len(_EXAMPLE_POSES), len(_DOF_NAMES)))
    for p, spec in enumerate(_EXAMPLE_POSES.values()):
        for name, deg in spec.items():
            out[p, _dof(name)] = np.radians(deg)
        if p:
            out[p] += np.radians(rng.normal(0.0, _EXAMPLE_JITTER_DEG, len(_DOF_NAMES)))
    return np.clip(out, _DOF_LIMITS[:, 0], _DOF_LIMITS[:, 1])


def _random_pose(rng):
    """A plausible random pose (D,) in radians.

    The fingers curl together loosely, DIP follows PIP, and abduction fades as a finger flexes
    (the collateral ligaments tighten).
    """
    lo, hi = _DOF_LIMITS.T
    angles = np.zeros(len(_DOF_NAMES))
    angles[:5] = rng.uniform(lo[:5], hi[:5])
    overall = rng.uniform(0.0, 1.0)
    for name in _FINGER_SPECS:
        mcp, abd, pip, dip = (_dof(f"{name}_{d}") for d in _FINGER_DOFS)
        curl = np.clip(overall + rng.normal(0.0, 0.3), 0.0, 1.0)
        angles[mcp] = np.clip(curl + rng.normal(0.0, 0.15), 0.0, 1.0) * hi[mcp]
        angles[pip] = np.clip(curl + rng.normal(0.0, 0.15), 0.0, 1.0) * hi[pip]
        angles[dip] = min(angles[pip] * rng.uniform(0.5, 0.8), hi[dip])
        angles[abd] = rng.uniform(-1.0, 1.0) * hi[abd] * (1.0 - 0.8 * angles[mcp] / hi[mcp])
    return angles


# A track frame must keep its bone capsules this far from interpenetrating, and differ from
# every example pose by at least this much in some joint angle.
_TRACK_PENETRATION_TOLERANCE = 0.001
_TRACK_NOVELTY = np.radians(4.0)
_FRAMES_PER_KEY = 40


def _track_angles(rng, n_frames, examples):
    """Joint angles (F, D) of a smooth, eased motion through seeded random key poses.

    Consecutive key poses are joined by a C2 ease (zero velocity and acceleration at the keys).
    A key is redrawn until every frame leading to it is free of interpenetration and novel.
    """
    n_keys = max(2, 1 + int(np.ceil(n_frames / _FRAMES_PER_KEY)))
    t = np.linspace(0.0, n_keys - 1.0, n_frames)
    segment = np.minimum(t.astype(int), n_keys - 2)
    ease = _smootherstep(2.0 * (t - segment) - 1.0)

    def acceptable(frames):
        novel = all(np.min(np.max(np.abs(examples - f), axis=1)) >= _TRACK_NOVELTY for f in frames)
        return novel and all(_penetration(f) <= _TRACK_PENETRATION_TOLERANCE for f in frames)

    keys = []
    for k in range(n_keys):
        for _ in range(1000):
            key = _random_pose(rng)
            frames = key[None] if k == 0 else keys[-1] + ease[segment == k - 1, None] * (key - keys[-1])
            if acceptable(np.vstack([frames, key[None]])):
                keys.append(key)
                break
        else:
            raise RuntimeError("could not draw an interpenetration-free track pose")
    keys = np.array(keys)
    return keys[segment] + ease[:, None] * (keys[segment + 1] - keys[segment])


# --------------------------------------------------------------------------------------------
# Control points and the skeleton over them
# --------------------------------------------------------------------------------------------

_CONTROL_LABELS = ("palm_center", "thumb_mcp", "thumb_ip", "thumb_tip") + tuple(
    f"{f}_{j}" for f in _FINGER_SPECS for j in ("mcp", "pip", "dip", "tip"))


def _control_vertices(vertices, normals):
    """The 20 control vertices (20,) of the low-res rest mesh, in ``_CONTROL_LABELS`` order.

    The palm centre is the palmar-facing vertex nearest the centre of the palm outline; the
    others are the vertices nearest points just above the dorsal surface over each joint, and
    just beyond each fingertip.
    """
    palmar = np.flatnonzero(normals[:, 2] < -0.7)
    centre = _PALM_POLYGON.mean(axis=0)
    controls = [palmar[np.argmin(np.linalg.norm(vertices[palmar, :2] - centre, axis=1))]]
    for digit in _DIGITS:
        # The thumb's CMC joint lies deep under the thenar eminence: no control over it.
        first = 1 if digit.name == "thumb" else 0
        targets = [digit.joints[k] + 2.0 * digit.radii[k] * digit.nail for k in range(first, 3)]
        targets.append(digit.tip + 2.0 * digit.radii[3] * digit.axis)
        controls += [int(np.argmin(np.linalg.norm(vertices - t, axis=1))) for t in targets]
    return np.array(controls, dtype=np.int32)


def _skeleton():
    """The ball-joint skeleton over the control points (JSON-ready dict)."""
    joints = [{"name": "palm_root", "control": 0, "parent": None, "type": "ball"},
              {"name": "thumb_root", "control": 0, "parent": None, "type": "ball"}]
    for c, label in enumerate(_CONTROL_LABELS[1:], start=1):
        if label.endswith("_mcp"):
            parent = 1 if label.startswith("thumb") else 0
        else:
            parent = len(joints) - 1  # the joint just before it on the same chain
        joints.append({"name": label, "control": c, "parent": parent, "type": "ball"})
    tips = [c for c, label in enumerate(_CONTROL_LABELS) if label.endswith("_tip")]
    return {"format": "sparsedeform-skeleton", "version": 1, "labels": list(_CONTROL_LABELS),
            "joints": joints, "end_effectors": sorted([0] + tips)}


# --------------------------------------------------------------------------------------------
# Posing a mesh
# --------------------------------------------------------------------------------------------

class _Deformer:
    """Everything about one rest mesh that does not depend on the pose.

    points: (N, 3) float64 rest vertices; faces: (T, 3) int; thinning: (15,) from
    :func:`_calibrate_thinning`; detail_width: if given, the crease half-width (m) of the fine
    detail of :func:`_detail_fields` (drawn from ``rng``), applied along the posed normals.
    """

    def __init__(self, points, faces, thinning, detail_width=None, rng=None):
        self.points = points
        self.faces = faces
        membership = _digit_membership(points)
        self.weights = _skinning_weights(points, membership)
        self.pivot = np.argmax(self.weights, axis=1)
        bulge, thin = _joint_fields(points, membership)
        self.bulges = bulge + thinning[:, None, None] * thin
        self.detail = (None if detail_width is None
                       else _detail_fields(points, membership, self.weights, detail_width, rng))
        self.incidence = sp.csr_matrix(
            (np.ones(faces.size), (faces.reshape(-1), np.repeat(np.arange(len(faces)), 3))),
            shape=(len(points), len(faces)))

    def normals(self, vertices):
        tri = vertices[self.faces]
        return _unit(self.incidence @ np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]))

    def pose(self, angles, transforms):
        """Posed vertices (N, 3) and the detail depth (N,) along the inward normal (zeros without detail)."""
        turn = _cupping_angles(self.points, _cupping(angles))
        # The bulges are rest-space displacements, so the skinning carries them along.
        swollen = self.points + np.einsum("j,jnk->nk", _bulge_drives(angles), self.bulges)
        posed = _dual_quaternion_skinning(swollen, self.weights, self.pivot, transforms, turn)
        if self.detail is None:
            return posed, np.zeros(len(posed))
        fields, drives = self.detail
        depth = np.array([d.depth(angles) for d in drives]) @ fields
        return posed - depth[:, None] * self.normals(posed), depth


# --------------------------------------------------------------------------------------------
# Public API
# --------------------------------------------------------------------------------------------

@dataclass
class HandData:
    """The generated hand: rest meshes, example poses, a test track and the generator's rig.

    ``V``/``T`` count the low-res mesh, ``Vh``/``Th`` the high-res one (Loop subdivision of the
    low-res rest topology), ``P = 14`` example poses, ``F`` track frames, ``K = 20`` controls,
    ``B = 16`` bones, ``D = 21`` joint angles. Per-pose vertex arrays are float32, as written to
    disk; everything else is float64 unless stated.

    Attributes
    ----------
    rest_vertices : (V, 3) float64
        The low-res rest pose (fingers straight, slightly spread, thumb abducted).
    faces : (T, 3) int32
        Low-res triangles, outward oriented.
    rest_vertices_high : (Vh, 3) float64
        The smooth high-res rest (the subdivided low-res rest, without creases).
    faces_high : (Th, 3) int32
        High-res triangles.
    example_names : tuple of P str
        Pose names, ``"rest"`` first.
    example_angles : (P, D) float64
        Joint angles of the examples, radians (see ``dof_names``).
    example_vertices : (P, V, 3) float32
        Low-res examples: skinning, bulges and cupping, no fine detail.
    example_vertices_high : (P, Vh, 3) float32
        High-res examples, with creases.
    example_detail_depth : (P, Vh) float64
        Crease depth of each high-res example along the inward normal (negative: a fold).
    example_bone_transforms : (P, B, 4, 4) float64
        Rest-to-pose rigid transform of each bone in each example.
    track_angles : (F, D) float64
        Joint angles of the test track.
    track_vertices : (F, V, 3) float32
        Ground-truth low-res meshes of the track.
    track_vertices_high : (F, Vh, 3) float32
        Ground-truth high-res meshes of the track.
    track_bone_transforms : (F, B, 4, 4) float64
        Bone transforms of the track.
    tracks : (F, K, 3) float64
        Control-vertex positions of each track frame (from ``track_vertices`` before rounding).
    visible : (F, K) bool
        All True.
    fps : float
        Frame rate of the track, 30.
    controls : (K,) int32
        Control vertex indices into the low-res mesh.
    labels : tuple of K str
        Control names, ``palm_center`` then thumb, index, middle, ring, pinky, base to tip.
    skeleton : dict
        The ball-joint skeleton over the controls: the content of ``skeleton.json``.
    bone_names : tuple of B str
        ``palm`` then three bones per digit, thumb first.
    bone_parents : (B,) int64
        Parent bone of each bone, -1 for the palm (the fixed root).
    weights : (V, B) float64
        The generator's skinning weights of the low-res rest vertices.
    weights_high : (Vh, B) float64
        The same function of rest position, at the high-res rest vertices.
    dof_names : tuple of D str
        Joint-angle names: the thumb's CMC flexion, abduction and twist, MCP and IP flexion, then
        per finger MCP flexion and abduction, PIP and DIP flexion.
    dof_limits : (D, 2) float64
        Lower and upper limit of each joint angle, radians.
    seed, resolution, subdivisions : int, str, int
        The generator's arguments.
    min_angle_deg : float
        Smallest interior angle of the low-res rest triangles, degrees.
    """

    rest_vertices: np.ndarray
    faces: np.ndarray
    rest_vertices_high: np.ndarray
    faces_high: np.ndarray
    example_names: tuple[str, ...]
    example_angles: np.ndarray
    example_vertices: np.ndarray
    example_vertices_high: np.ndarray
    example_detail_depth: np.ndarray
    example_bone_transforms: np.ndarray
    track_angles: np.ndarray
    track_vertices: np.ndarray
    track_vertices_high: np.ndarray
    track_bone_transforms: np.ndarray
    tracks: np.ndarray
    visible: np.ndarray
    fps: float
    controls: np.ndarray
    labels: tuple[str, ...]
    skeleton: dict
    bone_names: tuple[str, ...]
    bone_parents: np.ndarray
    weights: np.ndarray
    weights_high: np.ndarray
    dof_names: tuple[str, ...]
    dof_limits: np.ndarray
    seed: int
    resolution: str
    subdivisions: int
    min_angle_deg: float

    def write(self, out_dir):
        """Write the data set files into ``out_dir`` (created if missing), each atomically.

        Files: ``examples.npz``, ``details.npz``, ``skeleton.json``, ``track.npz``,
        ``truth.npz`` and ``README.txt``; see :func:`generate_hand`.
        """
        out = Path(out_dir)
        if out.exists() and not out.is_dir():
            raise InputError(f"out_dir {str(out)!r} exists and is not a directory")
        out.mkdir(parents=True, exist_ok=True)
        labels = np.array(self.labels)
        faces, faces_high = self.faces.astype(np.int32), self.faces_high.astype(np.int32)
        _write_npz(out / "examples.npz", vertices=self.example_vertices.astype(np.float32), faces=faces,
                   controls=self.controls.astype(np.int32), labels=labels, names=np.array(self.example_names))
        _write_npz(out / "details.npz", vertices=self.example_vertices_high.astype(np.float32),
                   faces=faces_high)
        _write_atomic(out / "skeleton.json", (json.dumps(self.skeleton, indent=2) + "\n").encode())
        _write_npz(out / "track.npz", tracks=self.tracks.astype(np.float64),
                   visible=self.visible.astype(bool), fps=np.float64(self.fps), labels=labels)
        _write_npz(out / "truth.npz", vertices=self.track_vertices.astype(np.float32),
                   vertices_high=self.track_vertices_high.astype(np.float32), faces=faces,
                   faces_high=faces_high)
        _write_atomic(out / "README.txt", self._readme().encode())

    def _readme(self):
        v, t = len(self.rest_vertices), len(self.faces)
        vh, th = len(self.rest_vertices_high), len(self.faces_high)
        p, f = len(self.example_names), len(self.tracks)
        names = textwrap.fill(", ".join(self.example_names), 95, initial_indent=" " * 15,
                              subsequent_indent=" " * 15)
        return f"""sparsedeform built-in demo data: a procedural right hand
(sparsedeform.hand.generate_hand(seed={self.seed}, resolution={self.resolution!r},
 n_track_frames={f}, subdivisions={self.subdivisions}))

Units: metres. Axes: wrist-crease centre at the origin, +y towards the fingertips, +z dorsal
(back of the hand), thumb on the -x side. Low-res mesh: V={v} vertices, T={t} triangles
(closed, genus 0, smallest angle {self.min_angle_deg:.1f} deg). High-res mesh: Vh={vh}, Th={th}
({self.subdivisions} level(s) of Loop subdivision of the low-res rest topology).

The poses are dual quaternion skinning of 16 bones (21 joint angles) with volume-preserving
joint bulges and palm cupping, not linear blend skinning; the high-res poses add pose-dependent
creases (finger flexion creases, dorsal knuckle wrinkles, heart/head/life lines). The same seed
gives the same files; the rest geometry does not depend on the seed.

examples.npz   vertices float32 ({p}, {v}, 3)  low-res example poses, no fine detail
               faces int32 ({t}, 3); controls int32 (20,) control vertex indices;
               labels str (20,) control names; names str ({p},) pose names:
{names}
details.npz    vertices float32 ({p}, {vh}, 3)  the same poses at high resolution, with detail
               faces int32 ({th}, 3)
skeleton.json  ball joints over the controls: two roots on control 0 (palm_root, thumb_root),
               chains base to tip, end_effectors (palm centre and fingertips), labels
track.npz      tracks float64 ({f}, 20, 3) control positions of a novel test motion;
               visible bool ({f}, 20); fps float ({self.fps:g}); labels str (20,)
truth.npz      vertices float32 ({f}, {v}, 3), vertices_high float32 ({f}, {vh}, 3): ground
               truth of every track frame; faces, faces_high int32
"""


def _write_atomic(path, data):
    """Write bytes to ``path`` through a temporary file in the same directory, then rename."""
    # Not mkstemp: its files are private (0600); a plain exclusive create honours the umask.
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    try:
        with open(tmp, "xb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def _write_npz(path, **arrays):
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    _write_atomic(path, buffer.getvalue())


def _is_integer(x):
    return isinstance(x, (int, np.integer)) and not isinstance(x, bool)


def _validate(out_dir, seed, resolution, n_track_frames, subdivisions):
    """Raise :class:`InputError` on a bad argument, before any work is done."""
    if out_dir is not None:
        if not isinstance(out_dir, (str, os.PathLike)):
            raise InputError(f"out_dir must be a path or None, got {type(out_dir).__name__}")
        if Path(out_dir).exists() and not Path(out_dir).is_dir():
            raise InputError(f"out_dir {str(out_dir)!r} exists and is not a directory")
    if not _is_integer(seed) or seed < 0:
        raise InputError(f"seed must be a non-negative integer, got {seed!r}")
    if not isinstance(resolution, str) or resolution not in _GRID_SPACING:
        raise InputError(f"resolution must be one of {sorted(_GRID_SPACING)}, got {resolution!r}")
    if not _is_integer(n_track_frames) or not 2 <= n_track_frames <= 100_000:
        raise InputError(f"n_track_frames must be an integer in [2, 100000], got {n_track_frames!r}")
    if not _is_integer(subdivisions) or subdivisions not in (1, 2):
        raise InputError(f"subdivisions must be 1 or 2, got {subdivisions!r}")


def generate_hand(out_dir: str | os.PathLike | None = None, *, seed: int = 0, resolution: str = "default",
                  n_track_frames: int = 120, subdivisions: int = 1) -> HandData:
    """Generate the built-in hand data set: 14 example poses, a novel test track and its truth.

    The rest geometry is the same for every seed; the seed drives the example-pose jitter, the
    crease variations and the test track, and the same seed gives identical arrays.

    The poses are not linear blend skinning: 16 bones driven by 21 joint angles deform the mesh
    by dual quaternion skinning with smooth weights that are a function of rest position, with
    flexion about pivots palmar of the finger axes, volume-preserving joint bulges (the flexion
    side swells, the stretched side thins, calibrated so a flexed joint keeps the mesh volume)
    and a cupping of the palm in a grip. The high-res poses evaluate the same deformation at the
    subdivided rest vertices and add creases along the posed vertex normals: finger flexion
    creases that deepen and fold with flexion, dorsal knuckle wrinkles that show when the joint
    is extended, and heart, head and life lines that deepen as the fingers flex or the thumb
    opposes. The test track eases through seeded random key poses, rejecting interpenetrating
    or example-like frames.

    Parameters
    ----------
    out_dir : str or os.PathLike, optional
        Folder to write ``examples.npz``, ``details.npz``, ``skeleton.json``, ``track.npz``,
        ``truth.npz`` and ``README.txt`` into (created if missing; see :meth:`HandData.write`).
        Nothing is written when None.
    seed : int
        Non-negative seed for ``numpy.random.default_rng``.
    resolution : {"default", "small"}
        ``"default"``: a low-res mesh of 12,610 vertices; ``"small"``: 2,880, for fast tests.
    n_track_frames : int
        Frames of the test track (at 30 fps), at least 2.
    subdivisions : {1, 2}
        Loop subdivision levels from the low-res to the high-res mesh (4x or 16x the triangles).

    Returns
    -------
    HandData
        Every array of the files, plus the generator's bone transforms, weights and joint angles.

    Raises
    ------
    InputError
        An argument is out of range, or ``out_dir`` exists and is not a directory.
    """
    _validate(out_dir, seed, resolution, n_track_frames, subdivisions)
    rng = np.random.default_rng(seed)
    vertices, faces = _rest_mesh(_GRID_SPACING[resolution])
    vertices_high, faces_high = loop_subdivide(vertices, faces, subdivisions)

    thinning = _calibrate_thinning(vertices, faces)
    low = _Deformer(vertices, faces, thinning)
    edges = _unique_edges(faces_high)
    edge_length = float(np.mean(np.linalg.norm(np.diff(vertices_high[edges], axis=1)[:, 0], axis=1)))
    # Grooves narrower than about 1.5 edges alias into zigzags on the high-res mesh.
    width = max(0.00045, 1.5 * edge_length)
    high = _Deformer(vertices_high, faces_high, thinning, width, rng)

    example_angles = _example_angles(rng)
    track_angles = _track_angles(rng, n_track_frames, example_angles)

    def pose_all(angle_sets):
        transforms = np.array([_bone_transforms(a) for a in angle_sets])
        lo = np.empty((len(angle_sets), len(vertices), 3))
        hi = np.empty((len(angle_sets), len(vertices_high), 3), dtype=np.float32)
        depth = np.empty((len(angle_sets), len(vertices_high)))
        for p, (a, t) in enumerate(zip(angle_sets, transforms)):
            lo[p] = low.pose(a, t)[0]
            hi[p], depth[p] = high.pose(a, t)
        return transforms, lo, hi, depth

    ex_transforms, ex_low, ex_high, ex_depth = pose_all(example_angles)
    tr_transforms, tr_low, tr_high, _ = pose_all(track_angles)
    controls = _control_vertices(vertices, low.normals(vertices))
    data = HandData(
        rest_vertices=vertices, faces=faces.astype(np.int32),
        rest_vertices_high=vertices_high, faces_high=faces_high.astype(np.int32),
        example_names=tuple(_EXAMPLE_POSES), example_angles=example_angles,
        example_vertices=ex_low.astype(np.float32), example_vertices_high=ex_high,
        example_detail_depth=ex_depth, example_bone_transforms=ex_transforms,
        track_angles=track_angles, track_vertices=tr_low.astype(np.float32), track_vertices_high=tr_high,
        track_bone_transforms=tr_transforms, tracks=tr_low[:, controls],
        visible=np.ones((n_track_frames, len(controls)), dtype=bool), fps=30.0,
        controls=controls, labels=_CONTROL_LABELS, skeleton=_skeleton(),
        bone_names=_BONE_NAMES, bone_parents=_BONE_PARENTS.copy(),
        weights=low.weights, weights_high=high.weights,
        dof_names=_DOF_NAMES, dof_limits=_DOF_LIMITS.copy(),
        seed=int(seed), resolution=resolution, subdivisions=int(subdivisions),
        min_angle_deg=float(np.degrees(_triangle_angles(vertices, faces).min())),
    )
    if out_dir is not None:
        data.write(out_dir)
    return data


def lbs_fit_error(hand: HandData) -> float:
    """How far the example poses are from linear blend skinning with the true bones.

    Fits, per low-res vertex, non-negative weights summing to one over its 4 most influential
    bones (the largest generator weights, i.e. the bones nearest the vertex) to the 14 low-res
    examples, given the generator's bone transforms. The constrained least squares problem is
    solved exactly by enumerating the supports of the weight vector.

    Parameters
    ----------
    hand : HandData
        The generated data; its examples, bone transforms and weights are used.

    Returns
    -------
    float
        The RMS vertex error of the best LBS fit over all examples, divided by the largest side
        of the rest pose's bounding box.
    """
    rest = np.asarray(hand.rest_vertices, dtype=np.float64)
    targets = np.asarray(hand.example_vertices, dtype=np.float64)  # (P, V, 3)
    transforms = np.asarray(hand.example_bone_transforms, dtype=np.float64)  # (P, B, 4, 4)
    n_poses, n_vertices = targets.shape[:2]
    bones = np.argsort(-hand.weights, axis=1, kind="stable")[:, :4]  # (V, 4)
    # Column c of vertex v: the vertex moved rigidly by its c-th candidate bone in every pose.
    moved = np.einsum("pbij,vj->pvbi", transforms[:, :, :3, :3], rest) + transforms[:, None, :, :3, 3]
    cols = np.take_along_axis(moved, bones[None, :, :, None], axis=2)  # (P, V, 4, 3)
    a = cols.transpose(1, 0, 3, 2).reshape(n_vertices, 3 * n_poses, 4)
    y = targets.transpose(1, 0, 2).reshape(n_vertices, 3 * n_poses)
    best = np.full(n_vertices, np.inf)
    for mask in range(1, 16):
        support = [c for c in range(4) if mask >> c & 1]
        m = len(support)
        sub = a[:, :, support]
        kkt = np.zeros((n_vertices, m + 1, m + 1))
        kkt[:, :m, :m] = np.einsum("vri,vrj->vij", sub, sub)
        kkt[:, :m, m] = kkt[:, m, :m] = 1.0
        kkt[:, :m, :m] += 1e-12 * np.eye(m)
        rhs = np.concatenate([np.einsum("vri,vr->vi", sub, y), np.ones((n_vertices, 1))], axis=1)
        w = np.linalg.solve(kkt, rhs[..., None])[:, :m, 0]
        residual = np.sum((np.einsum("vri,vi->vr", sub, w) - y) ** 2, axis=1)
        feasible = np.all(w >= -1e-9, axis=1)
        best = np.where(feasible, np.minimum(best, residual), best)
    rms = np.sqrt(best.sum() / (n_poses * n_vertices))
    return float(rms / np.max(np.ptp(rest, axis=0)))
