"""Fixtures shared by the test modules: the small demo hand, generated once per session."""

import pytest

import sparsedeform as sd


@pytest.fixture(scope="session")
def hand():
    """The small demo hand in memory (14 examples, 2,880 vertices, a 4-frame track)."""
    return sd.generate_hand(resolution="small", n_track_frames=4)


@pytest.fixture(scope="session")
def examples(hand):
    return sd.ExampleSet(hand.example_vertices, hand.faces, controls=hand.controls)


@pytest.fixture(scope="session")
def hand_dir(tmp_path_factory):
    """The small demo hand on disk (14 examples, 2,880 vertices, 20 controls, a 6-frame track);
    read only."""
    out = tmp_path_factory.mktemp("hand")
    sd.generate_hand(out, resolution="small", n_track_frames=6)
    return out
