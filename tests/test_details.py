"""The fine-scale layer: training with details, detailed synthesis, its modes, files and errors.

Runs on the small demo hand (2,880 vertices, high-res 11,514 = one Loop level) with 60 bones.
"""

from __future__ import annotations

import numpy as np
import pytest

import sparsedeform as sd
from sparsedeform.details import DETAIL_MODES, mean_normal_angle, normal_angles
from sparsedeform.errors import FormatError, InputError
from sparsedeform.model import Model

BONES = 60


@pytest.fixture(scope="module")
def high(hand):
    return sd.ExampleSet(hand.example_vertices_high, hand.faces_high)


@pytest.fixture(scope="module")
def detailed(examples, high):
    return Model.fit(examples, bones=BONES, details=high, align=False)


def test_detailed_synthesis_shapes_and_modes(detailed, examples, high):
    info = detailed.detail_info
    assert detailed.has_details and detailed.detail_levels == 1
    assert info["detailed_vertices"] == high.n_vertices and info["direct"] == examples.n_frames
    assert info["bytes_per_vertex"] == 16 + 2 * examples.n_frames <= 64
    np.testing.assert_array_equal(detailed.detailed_faces, high.faces)
    c = examples.vertices[:3][:, examples.controls]
    batch = detailed.synthesize(c, details=True)
    assert batch.shape == (3, high.n_vertices, 3)
    for mode in DETAIL_MODES:
        base, d = detailed.synthesize_detailed(c[1], mode)
        assert base.shape == (examples.n_vertices, 3) and d.shape == (high.n_vertices, 3)
        np.testing.assert_array_equal(base, detailed.synthesize(c[1]))
    np.testing.assert_array_equal(batch[1], detailed.synthesize(c[1], details=True))
    _, _, t = detailed.synthesize_detailed_timed(c[0])
    assert set(t) == {"rotations", "translations", "skinning", "subdivide", "normals_displace"}


def test_synthesis_into_a_given_array_equals_the_new_one_and_checks_it(detailed, examples, high):
    c = examples.vertices[:2][:, examples.controls]
    out = np.full((high.n_vertices, 3), np.nan)
    base_out = np.full((examples.n_vertices, 3), np.nan)
    for f in range(2):  # the second frame overwrites the first's values (and the kept base buffer)
        for mode in DETAIL_MODES:
            assert detailed.synthesize(c[f], details=True, mode=mode, out=out) is out
            np.testing.assert_array_equal(out, detailed.synthesize(c[f], details=True, mode=mode))
        assert detailed.synthesize(c[f], out=base_out) is base_out
        np.testing.assert_array_equal(base_out, detailed.synthesize(c[f]))
    wrong = {"a base-sized array for details": (np.zeros((examples.n_vertices, 3)), True),
             "float32": (np.zeros((high.n_vertices, 3), np.float32), True),
             "Fortran order": (np.zeros((high.n_vertices, 3), order="F"), True),
             "read-only": (np.zeros((high.n_vertices, 3)), True),
             "a list": ([[0.0] * 3] * high.n_vertices, True),
             "a detailed-sized array for the base": (np.zeros((high.n_vertices, 3)), False)}
    wrong["read-only"][0].flags.writeable = False
    for what, (bad, details) in wrong.items():
        with pytest.raises(InputError, match="out must"):
            detailed.synthesize(c[0], details=details, out=bad)
    with pytest.raises(InputError, match="one frame"):
        detailed.synthesize(c, details=True, out=out)
    with pytest.raises(InputError, match="NaN|finite"):
        detailed.synthesize(np.full_like(c[0], np.nan), details=True, out=out)


def test_training_poses_get_their_details(detailed, examples, high):
    """At a training pose, predicted details are closer to the true high-res mesh, in normal
    angle, than no details and than the reference pose's static map."""
    f = 5
    c = examples.vertices[f][examples.controls]
    errors = {m: mean_normal_angle(detailed.synthesize(c, details=True, mode=m), high.vertices[f], high.faces)
              for m in DETAIL_MODES}
    assert errors["predicted"] < 0.8 * errors["none"], errors
    assert errors["predicted"] < errors["static"], errors


def test_one_example_reproduces_its_detail(examples, high):
    one = sd.ExampleSet(examples.vertices[:1], examples.faces, controls=examples.controls)
    m = Model.fit(one, bones=BONES, details=high.vertices[:1], detail_faces=high.faces, align=False)
    base, d = m.synthesize_detailed(examples.vertices[0][examples.controls])
    # Detail is measured along the normals, so the detailed mesh reproduces the true one up
    # to the tangential offsets the base's own error leaves.
    base_err = sd.rms_error(base, examples.vertices[0], examples.vertices[0])
    assert base_err < 1e-6
    assert mean_normal_angle(d, high.vertices[0], high.faces) < 0.5


def test_save_load_round_trip(detailed, examples, tmp_path):
    path = tmp_path / "d.model"
    detailed.save(path)
    back = Model.load(path)
    assert back.has_details and back.detail_info == detailed.detail_info
    c = examples.vertices[7][examples.controls]
    for mode in DETAIL_MODES:
        np.testing.assert_array_equal(back.synthesize(c, details=True, mode=mode),
                                      detailed.synthesize(c, details=True, mode=mode))
    assert back.to_bytes() == detailed.to_bytes()
    data = bytearray(path.read_bytes())
    with pytest.raises(FormatError):
        Model.from_bytes(bytes(data[: len(data) - 100]))


def test_smooth_source(examples):
    m = Model.fit(examples, bones=BONES, details="smooth", subdivisions=0, smoothing=10, align=False)
    info = m.detail_info
    assert info["source"] == "smooth" and info["smoothing"]["iterations"] == 10 and info["direct"] == examples.n_frames
    assert info["detailed_vertices"] == examples.n_vertices
    # The base is smooth, and the control points stay where they were.
    np.testing.assert_allclose(m.rest[examples.controls], examples.vertices[0][examples.controls])
    assert not np.allclose(m.rest, examples.vertices[0])
    c = examples.vertices[4][examples.controls]
    pred = m.synthesize(c, details=True)
    none = m.synthesize(c, details=True, mode="none")
    truth = examples.vertices[4]
    assert mean_normal_angle(pred, truth, examples.faces) < mean_normal_angle(none, truth, examples.faces)


def test_models_without_details(examples):
    m = Model.fit(examples, bones=BONES, align=False)
    assert not m.has_details and m.detail_levels is None and m.detailed_faces is None and m.detail_info is None
    with pytest.raises(InputError, match="no detail layer"):
        m.synthesize(examples.vertices[0][examples.controls], details=True)
    assert Model.from_bytes(m.to_bytes()).detail_info is None


def test_cascaded_needs_bones(examples):
    m = Model.fit(examples, method="ridge", details="smooth", subdivisions=0, align=False)
    c = examples.vertices[2][examples.controls]
    assert m.synthesize(c, details=True).shape == (examples.n_vertices, 3)
    with pytest.raises(InputError, match="bone method"):
        m.synthesize(c, details=True, mode="cascaded")


def test_bad_input(detailed, examples, high):
    c = examples.vertices[0][examples.controls]
    with pytest.raises(InputError, match="unknown detail mode"):
        detailed.synthesize(c, details=True, mode="wrinkly")
    with pytest.raises(InputError, match="detail meshes for 14 examples"):
        Model.fit(examples, bones=BONES, details=high.vertices[:5], detail_faces=high.faces)
    with pytest.raises(InputError, match="detail_faces"):
        Model.fit(examples, bones=BONES, details=high.vertices)
    nan = high.vertices.copy()
    nan[3, 17, 1] = np.nan
    with pytest.raises(InputError, match="detail mesh 3 has a non-finite coordinate at vertex 17"):
        Model.fit(examples, bones=BONES, details=nan, detail_faces=high.faces)
    # A detail mesh whose faces point past its vertices (wrong vertex count).
    with pytest.raises(InputError, match="detail mesh 0"):
        Model.fit(examples, bones=BONES, details=high.vertices[:, :1000], detail_faces=high.faces)
    for bad in (3, -1, 1.5):
        with pytest.raises(InputError, match="subdivisions"):
            Model.fit(examples, bones=BONES, details="smooth", subdivisions=bad)
    with pytest.raises(InputError, match="smoothing"):
        Model.fit(examples, bones=BONES, details="smooth", smoothing=-2)
    with pytest.raises(InputError, match="μ"):
        Model.fit(examples, bones=BONES, details="smooth", smoothing_mu=-0.2)
    with pytest.raises(InputError):
        detailed.synthesize(c[:3], details=True)


def test_normal_angles():
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=2)
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    assert np.allclose(normal_angles(v, v, f), 0.0, atol=1e-6)
    assert np.allclose(normal_angles(v, 3.0 * v, f), 0.0, atol=1e-6)
    # Turned by θ about z, a normal n moves by arccos(cos θ + (1 − cos θ) n_z²).
    t = np.radians(30.0)
    r = np.array([[np.cos(t), -np.sin(t), 0.0], [np.sin(t), np.cos(t), 0.0], [0.0, 0.0, 1.0]])
    n = sd.vertex_normals(v, f)
    want = np.degrees(np.arccos(np.clip(np.cos(t) + (1 - np.cos(t)) * n[:, 2] ** 2, -1, 1)))
    np.testing.assert_allclose(normal_angles(v, v @ r.T, f), want, atol=1e-4)


def test_local_normal_angles_measure_the_detail_alone():
    from sparsedeform.details import local_normal_angles

    rng = np.random.default_rng(3)

    def unit(x):
        return x / np.linalg.norm(x, axis=1, keepdims=True)

    truth_base, pred_base = unit(rng.normal(size=(50, 3))), unit(rng.normal(size=(50, 3)))
    tilt = np.array([0.1, 0.0, 1.0]) / np.linalg.norm([0.1, 0.0, 1.0])  # the detail: a tilt of the base normal

    def tilted(n):
        # Turn each base normal by the same small rotation about an axis perpendicular to it.
        axis = unit(np.cross(n, [0.0, 0.0, 1.0]) + 1e-9)
        ang = np.arctan2(tilt[0], tilt[2])
        return n * np.cos(ang) + np.cross(axis, n) * np.sin(ang) + axis * np.einsum("ij,ij->i", axis, n)[:, None] * (1 - np.cos(ang))
    # No detail predicted: the truth's own tilt; the base error does not count.
    none = local_normal_angles(pred_base, pred_base, tilted(truth_base), truth_base)
    np.testing.assert_allclose(none, np.degrees(np.arctan2(tilt[0], tilt[2])), atol=1e-9)
    # Predicted = truth in the local frame: 0 however far apart the bases are.
    same = local_normal_angles(truth_base, truth_base, truth_base, truth_base)
    assert np.abs(same).max() < 1e-9
