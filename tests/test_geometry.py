"""Geometry and registration through the Python API: invariants and reference values."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

import sparsedeform as sd
from sparsedeform.errors import InputError


def _rotation(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


@pytest.fixture(scope="module")
def sphere():
    m = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    return np.asarray(m.vertices, float), np.asarray(m.faces, np.int64)


@pytest.mark.parametrize("n,seed", [(3, 0), (50, 1), (5000, 2)])
def test_kabsch_recovers_known_rigid_motion(n, seed):
    rng = np.random.default_rng(seed)
    src = rng.normal(size=(n, 3)) * [1.0, 2.0, 0.5]
    r = _rotation(rng.normal(size=3), 2.5)
    t = rng.normal(size=3) * 10
    tr = sd.rigid_align(src, src @ r.T + t)
    assert np.abs(tr.rotation - r).max() < 1e-9
    assert np.abs(tr.translation - t).max() < 1e-9
    assert tr.scale == 1.0
    back = tr.inverse().apply(tr.apply(src))
    assert np.abs(back - src).max() < 1e-9


def test_kabsch_on_corresponding_points_only():
    rng = np.random.default_rng(3)
    src = rng.normal(size=(200, 3))
    r = _rotation([1, 2, 3], 0.7)
    dst = src @ r.T + [1, 2, 3]
    dst[20:] += rng.normal(size=(180, 3))  # only the first 20 correspond exactly
    tr = sd.rigid_align(src, dst, indices=range(20))
    assert np.abs(tr.rotation - r).max() < 1e-9
    with pytest.raises(InputError, match="out of range"):
        sd.rigid_align(src, dst, indices=[0, 1, 500])


def test_align_frames_undoes_rigid_motions():
    rng = np.random.default_rng(4)
    ref = rng.normal(size=(100, 3))
    frames = [ref] + [ref @ _rotation(rng.normal(size=3), a).T + rng.normal(size=3) for a in (0.3, 2.0, 3.0)]
    aligned, transforms = sd.align_frames(np.stack(frames))
    assert np.abs(aligned - ref).max() < 1e-9
    assert len(transforms) == 4


def test_rms_error_reference_value_and_rigid_invariance():
    rng = np.random.default_rng(5)
    truth = rng.normal(size=(300, 3))
    pred = truth + rng.normal(scale=0.01, size=truth.shape)
    side = np.ptp(truth, axis=0).max()
    want = np.sqrt(np.mean(np.sum((pred - truth) ** 2, axis=1))) / side
    assert sd.rms_error(pred, truth, truth) == pytest.approx(want, rel=1e-12)
    r, t = _rotation([0, 1, 1], 1.0), np.array([3.0, 0, 0])
    assert sd.rms_error(pred @ r.T + t, truth @ r.T + t, truth) == pytest.approx(want, rel=1e-9)


def test_geodesic_on_sphere_matches_great_circles(sphere):
    v, f = sphere
    g = sd.Geodesic(v, f)
    src = int(np.argmax(v[:, 2]))
    d = g.distance([src], method="heat")
    exact = np.arccos(np.clip(v @ v[src], -1, 1))
    far = exact > 0.1
    assert np.mean(np.abs(d[far] - exact[far]) / exact[far]) < 0.02
    assert np.max(np.abs(d - exact)) < 0.02 * np.pi


def test_geodesic_on_plane_matches_euclidean():
    n = 51
    xs, ys = np.meshgrid(np.linspace(0, 2, n), np.linspace(0, 1, n))
    v = np.stack([xs.ravel(), ys.ravel(), np.zeros(n * n)], axis=1)
    i = np.arange(n - 1)
    a = (i[None, :] + n * i[:, None]).ravel()
    f = np.concatenate([np.stack([a, a + 1, a + n + 1], 1), np.stack([a, a + n + 1, a + n], 1)])
    src = (n // 2) * n + n // 2
    d = sd.Geodesic(v, f).distance([src], method="heat")
    exact = np.linalg.norm(v - v[src], axis=1)
    far = exact > 0.1
    assert np.mean(np.abs(d[far] - exact[far]) / exact[far]) < 0.02


def test_edge_path_geodesics_bound_the_truth_and_hold_on_uneven_meshes(sphere):
    v, f = sphere
    g = sd.Geodesic(v, f)
    src = int(np.argmax(v[:, 2]))
    d = g.distance([src], method="edges")
    assert np.array_equal(d, g.distance([src]))  # the default
    exact = np.arccos(np.clip(v @ v[src], -1, 1))
    # Paths along edges are never shorter than the chord, and close to the great circle.
    assert d[src] == 0.0 and np.all(d >= np.linalg.norm(v - v[src], axis=1) - 1e-9)
    assert np.mean(np.abs(d - exact)[exact > 0.1] / exact[exact > 0.1]) < 0.15
    # Two sources: the distance to the nearer one.
    other = int(np.argmin(v[:, 2]))
    both = g.distance([src, other], method="edges")
    assert np.array_equal(both, np.minimum(d, g.distance([other], method="edges")))
    # A strip with one long sliver beside short edges: no vertex nearer than its chord.
    xs = np.concatenate([np.linspace(0, 1, 21), np.linspace(0, 1, 21)])
    strip = np.stack([xs, np.r_[np.zeros(21), 0.02 * np.ones(21)], np.zeros(42)], 1)
    tri = [[i, i + 1, 21 + i] for i in range(20)] + [[i + 1, 22 + i, 21 + i] for i in range(20)]
    e = sd.Geodesic(strip, np.array(tri)).distance([0], method="edges")
    assert np.all(e >= np.linalg.norm(strip - strip[0], axis=1) - 1e-12)
    with pytest.raises(sd.InputError, match="geodesic method"):
        g.distance([src], method="fast")


def test_geodesic_heat_is_built_on_first_use_and_its_options_are_checked(sphere):
    v, f = sphere
    with pytest.raises(sd.InputError, match="time factor"):
        sd.Geodesic(v, f, time_factor=0.0)
    # A degenerate triangle (all three corners at one point) makes a vertex of zero area:
    # the heat method refuses it when asked, edge paths still answer.
    vd = np.concatenate([v, [[2.0, 0, 0]] * 3])
    fd = np.concatenate([f, [[len(v), len(v) + 1, len(v) + 2]]])
    g = sd.Geodesic(vd, fd)
    d = g.distance([0])
    assert np.all(np.isinf(d[len(v):])) and np.all(np.isfinite(d[:len(v)]))
    with pytest.raises(sd.InputError, match="geodesic distance is undefined"):
        g.distance([0], method="heat")
    # Once built, the heat method is reused: a second query gives the same distances.
    h = sd.Geodesic(v, f)
    assert np.array_equal(h.distance([0], method="heat"), h.distance([0], method="heat"))


def test_suggest_controls_spreads_over_a_sphere(sphere):
    v, f = sphere
    idx = sd.suggest_controls(v, f, 6)
    assert len(set(idx.tolist())) == 6
    cos = v[idx] @ v[idx].T
    np.fill_diagonal(cos, -1)
    assert cos.max() < np.cos(np.pi / 2 - 0.3)  # pairwise at least ~73° apart
    assert np.array_equal(idx, sd.suggest_controls(v, f, 6))  # deterministic


def test_mesh_type(sphere):
    v, f = sphere
    m = sd.Mesh(v, f)
    e = m.edges()
    assert len(e) == 3 * len(f) // 2 and np.all(e[:, 0] < e[:, 1])
    n = m.vertex_normals()
    assert np.abs(np.linalg.norm(n, axis=1) - 1).max() < 1e-12
    assert np.mean(np.sum(n * v, axis=1)) > 0.999  # outward on a sphere
    nb = m.vertex_neighbours()
    assert sum(len(x) for x in nb) == 2 * len(e)
    assert m.largest_side() == pytest.approx(2.0, abs=1e-9)


def test_loop_subdivision_counts(sphere):
    v, f = sphere
    v1, f1 = sd.loop_subdivide(v, f, 1)
    assert len(v1) == len(v) + len(sd.Mesh(v, f).edges())
    assert len(f1) == 4 * len(f)
    with pytest.raises(InputError, match="levels"):
        sd.loop_subdivide(v, f, -1)


@pytest.mark.parametrize(
    "vertices,faces,match",
    [
        (np.zeros((3, 3)), np.array([[0, 1, 3]]), "vertex 3"),
        (np.zeros((3, 3)), np.array([[0, 1, 1]]), "repeats"),
        (np.zeros((3, 3)), np.array([[0, -1, 2]]), "negative"),
        (np.array([[0, 0, 0], [1, 0, 0], [np.nan, 0, 0]]), np.array([[0, 1, 2]]), "non-finite"),
        (np.zeros((3, 2)), np.array([[0, 1, 2]]), r"shape \(N, 3\)"),
        (np.zeros((3, 3)), np.zeros((0, 3), int), "no faces"),
    ],
)
def test_mesh_rejects_bad_input(vertices, faces, match):
    with pytest.raises(InputError, match=match):
        sd.Mesh(vertices, faces)
