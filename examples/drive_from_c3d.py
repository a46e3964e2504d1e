"""Drive a model from a C3D motion capture: label mapping, missing markers, filtering.

    python examples/drive_from_c3d.py [TAKE.c3d MODEL MAPPING.json] [--work DIR]

Without arguments it makes its own capture first: the small demo hand's test track at 120 Hz
as a marker set in millimetres, with three markers on the back of the hand for the rigid
alignment, moved away from the model's frame, with noise and 5% of the control markers
dropped, written with the project's C3D writer. It then does what a user with a real
take does: read the C3D (mm -> model units), resample it to 30 Hz, map the marker labels to
the model's controls, and synthesise in capture mode (rigid alignment, missing markers
filled, zero-phase filter, lower beta).
"""

import argparse
from pathlib import Path

import numpy as np

import sparsedeform as sd
from _demo_data import small_hand


def make_capture(hand: Path, work: Path):
    """A model, a noisy C3D take and its marker mapping, from the demo hand."""
    examples = sd.load_examples(hand / "examples.npz")
    model = sd.Model.fit(examples)
    model.save(work / "hand.model")
    track = sd.tracks.load(hand / "track.npz")  # 30 Hz, in the model's frame
    capture = sd.tracks.resample(track, 120.0)  # a capture runs faster than the animation
    # Three alignment markers "on the back of the hand", as in the paper: the three mesh
    # vertices, spread apart, that move least over the take.
    motion = model.synthesize(capture.positions)
    size = np.ptp(model.rest, axis=0).max()
    back = []
    for v in np.argsort(motion.std(axis=0).sum(axis=1)):
        if all(np.linalg.norm(model.rest[v] - model.rest[b]) > 0.2 * size for b in back):
            back.append(int(v))
        if len(back) == 3:
            break
    markers = np.concatenate([capture.positions, motion[:, back]], axis=1)
    labels = [f"M_{label}" for label in examples.labels] + ["BACK1", "BACK2", "BACK3"]
    # The capture room's frame: a rotation about z and an offset (undone by the alignment).
    angle = 0.4
    room_from_model = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    markers = markers @ room_from_model.T + np.array([0.3, -0.1, 0.05])
    rng = np.random.default_rng(0)
    markers = markers + rng.normal(scale=0.001 * size, size=markers.shape)  # 0.1% of the hand's size
    visible = np.ones(markers.shape[:2], dtype=bool)
    visible[:, :20][rng.random((len(markers), 20)) < 0.05] = False  # 5% of the control markers lost
    take = sd.Track(markers * 1000.0, visible, capture.fps, labels=labels)  # metres -> mm
    sd.tracks.save(work / "take.c3d", take)
    mapping = sd.tracks.MarkerMapping(controls=labels[:20], alignment=labels[20:],
                                      reference={label: model.rest[v].tolist() for label, v in zip(labels[20:], back)})
    sd.tracks.save_mapping(work / "markers.json", mapping)
    return work / "take.c3d", work / "hand.model", work / "markers.json", track


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("files", nargs="*", metavar="TAKE.c3d MODEL MAPPING.json")
    ap.add_argument("--work", default="example-output", help="folder for the outputs")
    args = ap.parse_args()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    clean = None
    if args.files:
        if len(args.files) != 3:
            ap.error("give TAKE.c3d MODEL MAPPING.json, or nothing for the built-in capture")
        take_path, model_path, mapping_path = map(Path, args.files)
    else:
        take_path, model_path, mapping_path, clean = make_capture(small_hand(work), work)

    model = sd.Model.load(model_path)
    take = sd.tracks.load(take_path, scale=0.001)  # mm -> m
    print(f"{take_path}: {take.n_frames} frames of {take.n_points} markers at {take.fps:g} Hz, "
          f"{int((~take.visible).sum())} marker samples missing")
    if take.fps != 30:
        take = sd.tracks.resample(take, 30)
    mapping = sd.tracks.load_mapping(mapping_path)
    frames = model.animate(take, capture=sd.CaptureSettings(mapping=mapping))
    print(f"synthesised {frames.n_frames} frames; {len(frames.filled_frames)} had a marker filled")
    sd.save_animation(work / "take.npz", frames)
    print(f"frames -> {work / 'take.npz'}")

    if clean is not None:  # how far from the clean keyframed synthesis the noisy take lands
        truth = model.synthesize(clean.positions)
        err = [sd.rms_error(a, b, model.rest) for a, b in zip(frames.vertices, truth)]
        print(f"against the clean track: mean Table 2 error {np.mean(err):.4f}, worst frame {np.max(err):.4f}")


if __name__ == "__main__":
    main()
