"""Train a model from a folder of OBJ files, with suggested control points.

    python examples/train_from_obj_folder.py [POSES_DIR] [--controls 16] [--work DIR]

POSES_DIR holds one OBJ (or PLY) per example pose, all of one mesh (same vertices and
triangles), read in natural order of their names. Without it, the small demo hand's 14
poses are written as OBJ files first, so the script runs anywhere.
"""

import argparse
from pathlib import Path

import numpy as np

import sparsedeform as sd
from _demo_data import small_hand


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("poses", nargs="?", help="folder of OBJ/PLY example poses")
    ap.add_argument("--controls", type=int, default=16, help="control points to suggest")
    ap.add_argument("--work", default="example-output", help="folder for the outputs")
    args = ap.parse_args()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)

    poses = Path(args.poses) if args.poses else None
    if poses is None:  # make a folder of OBJ files from the demo hand
        hand = sd.load_examples(small_hand(work) / "examples.npz")
        poses = work / "poses"
        poses.mkdir(exist_ok=True)
        for name, vertices in zip(hand.names, hand.vertices):
            sd.save_mesh(poses / f"{name}.obj", vertices, hand.faces)

    examples = sd.load_examples(poses)  # checks that every file has the same mesh
    print(f"{examples.n_frames} poses of {examples.n_vertices} vertices from {poses}")

    controls = sd.suggest_controls(examples.vertices[0], examples.faces, args.controls)
    sd.save_controls(work / "controls.txt", controls)
    print(f"suggested controls (geodesic farthest points): {controls.tolist()}")

    model = sd.Model.fit(examples, controls=controls)  # the default method, aligned to frame 0
    model.save(work / "model.model")
    print(f"trained {model.method}: {model.n_bones} bones -> {work / 'model.model'}")

    # Drive it: the control points of pose 3, moved into the model's rest frame.
    aligned, _ = sd.align_frames(examples.vertices)
    mesh = model.synthesize(aligned[3][controls])
    sd.save_mesh(work / "pose3.obj", mesh, model.faces)
    error = sd.rms_error(mesh, aligned[3], aligned[0])
    print(f"pose 3 from its {len(controls)} controls: Table 2 error {error:.5f} -> {work / 'pose3.obj'}")
    assert np.isfinite(mesh).all()


if __name__ == "__main__":
    main()
