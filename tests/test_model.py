"""The trained model: reproduction of its examples, invariances, file round trips, input errors.

Everything runs on the small demo hand (2,880 vertices, 14 examples, 20 controls) with 60
abstract bones, so that each fit takes a fraction of a second.
"""

from __future__ import annotations

import numpy as np
import pytest

import sparsedeform as sd
from sparsedeform.errors import FormatError, InputError
from sparsedeform.model import DEFAULT_METHOD, METHODS, Model

BONES = 60
BASELINES = ("ridge", "rbf")  # per-vertex regressions: no bones, exact at the examples


@pytest.fixture(scope="module")
def aligned(examples):
    """(F, V, 3) the examples rigidly aligned to frame 0: the frame every model lives in."""
    return sd.align_frames(examples.vertices, 0)[0]


@pytest.fixture(scope="module")
def models(examples):
    """One model per method, trained on first use."""
    cache: dict[str, Model] = {}

    def get(method: str) -> Model:
        if method not in cache:
            cache[method] = Model.fit(examples, method=method, bones=BONES)
        return cache[method]

    return get


def _rms(pred, truth, reference):
    return np.array([sd.rms_error(p, t, reference) for p, t in zip(pred, truth)])


def _random_rotation(seed):
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


# ---------------------------------------------------------------------------- training poses


def test_stretch_aware_method_beats_the_paper_on_training_poses(models, examples, aligned):
    ours = _rms(models(DEFAULT_METHOD).synthesize(aligned[:, examples.controls]), aligned, aligned[0])
    paper = _rms(models("local").synthesize(aligned[:, examples.controls]), aligned, aligned[0])
    assert ours.mean() < 0.5 * paper.mean(), (ours, paper)


def test_default_method_reproduces_every_training_pose(models, examples, aligned):
    model = models(DEFAULT_METHOD)
    err = _rms(model.synthesize(aligned[:, examples.controls]), aligned, aligned[0])
    # Every training pose within 0.5 % of the hand's length: the LBS fit itself is within
    # 0.2 %, and the stretch-aware translation solve adds little (the paper's solve drifts
    # by several times that; see test_stretch_aware_method_beats_the_paper_on_training_poses).
    assert err.max() < 0.005, err


@pytest.mark.parametrize("method", BASELINES)
def test_baselines_interpolate_the_training_poses(models, examples, aligned, method):
    err = _rms(models(method).synthesize(aligned[:, examples.controls]), aligned, aligned[0])
    assert err.max() < 1e-4, err


@pytest.mark.parametrize("method", METHODS)
def test_rest_controls_give_the_rest_pose(models, examples, method):
    model = models(method)
    out = model.synthesize(model.rest[examples.controls])
    assert sd.rms_error(out, model.rest, model.rest) < 2e-3


def test_lbs_fit_errors_are_small_and_reference_first(models, examples):
    lbs = models(DEFAULT_METHOD).lbs_errors
    assert lbs.shape == (examples.n_frames,)
    assert lbs[0] < 1e-9 and np.all(lbs < 5e-3)
    assert models("ridge").lbs_errors is None


@pytest.mark.parametrize("method", METHODS)
def test_every_method_trains_and_synthesises(models, examples, aligned, method):
    model = models(method)
    assert model.method == method
    assert model.n_examples == examples.n_frames
    assert np.array_equal(model.controls, examples.controls)
    assert (model.n_bones == 0) == (method in BASELINES)
    if method not in BASELINES:
        assert model.n_bones == BONES
        assert model.face_bone.shape == (examples.n_faces,)
    batch = model.synthesize(aligned[1:4, examples.controls])
    assert batch.shape == (3, examples.n_vertices, 3) and np.isfinite(batch).all()
    # the batch is the frames one by one, and the timed call gives the same vertices
    one = model.synthesize(aligned[2, examples.controls])
    np.testing.assert_allclose(batch[1], one, rtol=0, atol=1e-12)
    timed, stages = model.synthesize_timed(aligned[2, examples.controls])
    np.testing.assert_allclose(timed, one, rtol=0, atol=1e-12)
    assert {"rotations", "translations", "skinning"} <= set(stages)
    assert all(s >= 0 for s in stages.values())


# ---------------------------------------------------------------------------- invariances


@pytest.mark.parametrize("method", METHODS)
def test_translating_the_examples_translates_the_predictions(models, examples, aligned, method):
    shift = np.array([0.3, -0.2, 0.5])
    moved = Model.fit(examples.vertices + shift, examples.faces, examples.controls, method=method, bones=BONES)
    controls = aligned[:, examples.controls]
    np.testing.assert_allclose(moved.synthesize(controls + shift) - shift, models(method).synthesize(controls),
                               rtol=0, atol=1e-7)


@pytest.mark.parametrize("method", [DEFAULT_METHOD, *BASELINES])
def test_rotating_the_examples_rotates_the_predictions(models, examples, aligned, method):
    q = _random_rotation(1)
    moved = Model.fit(examples.vertices @ q.T, examples.faces, examples.controls, method=method, bones=BONES)
    controls = aligned[:, examples.controls]
    back = moved.synthesize(controls @ q.T) @ q
    err = _rms(back, models(method).synthesize(controls), aligned[0])
    if method in BASELINES:
        assert err.max() < 1e-9, err
    else:
        # Not exact: the abstract-bone clustering depends on the orientation (a different
        # partition of the triangles), which moves predictions by a fraction of their error.
        assert err.max() < 0.01, err


def test_rigid_motions_of_single_examples_are_aligned_away(models, examples, aligned):
    frames = examples.vertices.astype(np.float64).copy()
    for k in range(1, len(frames)):
        frames[k] = frames[k] @ _random_rotation(10 + k).T + np.random.default_rng(k).normal(size=3)
    moved = Model.fit(frames, examples.faces, examples.controls, bones=BONES)
    controls = aligned[:, examples.controls]
    err = _rms(moved.synthesize(controls), models(DEFAULT_METHOD).synthesize(controls), aligned[0])
    assert err.max() < 1e-6, err


def test_training_is_deterministic(models, examples):
    again = Model.fit(examples, method=DEFAULT_METHOD, bones=BONES)
    assert again.to_bytes() == models(DEFAULT_METHOD).to_bytes()


# ---------------------------------------------------------------------------- files


@pytest.mark.parametrize("method", [DEFAULT_METHOD, "ridge"])
def test_save_load_round_trip_is_bit_exact(models, examples, aligned, tmp_path, method):
    model = models(method)
    path = tmp_path / "hand.model"
    model.save(path)
    loaded = Model.load(path)
    assert loaded.to_bytes() == model.to_bytes()
    assert loaded.method == method and loaded.n_bones == model.n_bones
    assert loaded.options == model.options and loaded.beta == model.beta
    controls = aligned[:, examples.controls]
    assert np.array_equal(loaded.synthesize(controls), model.synthesize(controls))
    assert [p.name for p in tmp_path.iterdir()] == ["hand.model"]  # no temporary left


@pytest.fixture(scope="module")
def model_bytes(models):
    return models(DEFAULT_METHOD).to_bytes()


@pytest.mark.parametrize(
    "damage,match",
    [
        (lambda b: b[: len(b) // 2], "truncated"),
        (lambda b: b[:-1], "truncated"),
        (lambda b: b + b"\0", "padded"),
        (lambda b: b[:5], "truncated: 5 bytes, shorter than its 28-byte header"),
        (lambda b: b"", "the model file is empty (0 bytes)"),
        (lambda b: b"PK\x03\x04" + b[4:], "not a sparsedeform model"),
        (lambda b: b[:1000] + bytes([b[1000] ^ 0x10]) + b[1001:], "corrupt"),
        (lambda b: b[:-30] + bytes([b[-30] ^ 0x01]) + b[-29:], "corrupt"),
    ],
    ids=["half", "last-byte", "padded", "header", "empty", "magic", "flip-early", "flip-late"],
)
def test_damaged_model_files_are_format_errors_naming_the_file(model_bytes, tmp_path, damage, match):
    path = tmp_path / "broken.model"
    path.write_bytes(damage(model_bytes))
    with pytest.raises(FormatError, match="broken.model") as e:
        Model.load(path)
    assert match in str(e.value)


def test_missing_model_file(tmp_path):
    with pytest.raises(FormatError, match="nothing.model: no such model file"):
        Model.load(tmp_path / "nothing.model")


# ---------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "controls,match",
    [
        (np.zeros((19, 3)), "expected 20, got 19"),
        (np.zeros((21, 3)), "expected 20, got 21"),
        (np.zeros((2, 19, 3)), "expected 20"),
        (np.zeros((20, 2)), r"\(N, 3\)"),
        (np.zeros((20,)), r"\(K, 3\) or \(F, K, 3\)"),
        (np.full((20, 3), np.nan), "non-finite"),
        (np.where(np.arange(60).reshape(1, 20, 3) == 37, np.inf, 0.0).repeat(2, axis=0), "non-finite"),
    ],
    ids=["too-few", "too-many", "batch-too-few", "2-d", "1-d", "nan", "inf-in-batch"],
)
def test_bad_control_positions_are_input_errors(models, controls, match):
    with pytest.raises(InputError, match=match):
        models(DEFAULT_METHOD).synthesize(controls)


def test_unknown_method_lists_every_method(examples):
    with pytest.raises(InputError, match="unknown method 'nope'") as e:
        Model.fit(examples, method="nope")
    assert all(m in str(e.value) for m in METHODS)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(controls=[0, 1, 99999]), "out of range"),
        (dict(controls=[3, 3]), "both vertex 3"),
        (dict(controls=[]), "list of control points is empty"),
        (dict(bones=0), "bones"),
        (dict(kc=0), "kc"),
        (dict(max_influences=9), "max_influences"),
        (dict(beta=-1.0), "β"),
        (dict(reference=14), "reference example 14"),
    ],
)
def test_bad_fit_options_are_input_errors(examples, kwargs, match):
    with pytest.raises(InputError, match=match):
        Model.fit(examples, **{"bones": BONES, **kwargs})


def test_examples_without_controls_need_them(examples):
    bare = sd.ExampleSet(examples.vertices, examples.faces)
    with pytest.raises(InputError, match="no control points"):
        Model.fit(bare, bones=BONES)
    with pytest.raises(InputError, match="faces are required"):
        Model.fit(examples.vertices, controls=examples.controls)
