"""Synthesise a whole track in one batch and write it as one time-sampled USD file.

    python examples/batch_to_usd.py [MODEL TRACK] [--out frames.usda] [--work DIR]

Without arguments it trains on the small demo hand and uses its test track. The USD output
needs ``usd-core`` (``pip install 'sparsedeform[usd]'``); without it the script says so and
writes the frames as ``.npz`` instead.
"""

import argparse
import time
from pathlib import Path

import sparsedeform as sd
from _demo_data import small_hand
from sparsedeform.usd import usd_available


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("files", nargs="*", metavar="MODEL TRACK")
    ap.add_argument("--out", default="frames.usda", help="output file in the work folder (.usd, .usda, .usdc)")
    ap.add_argument("--work", default="example-output", help="folder for the outputs")
    args = ap.parse_args()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    if args.files:
        if len(args.files) != 2:
            ap.error("give MODEL TRACK, or nothing for the demo hand")
        model, track = sd.Model.load(args.files[0]), sd.tracks.load(args.files[1])
    else:
        hand = small_hand(work)
        model, track = sd.Model.fit(sd.load_examples(hand / "examples.npz")), sd.tracks.load(hand / "track.npz")

    start = time.perf_counter()
    frames = model.animate(track)  # every frame in one batch (the Rust core, in parallel)
    seconds = time.perf_counter() - start
    print(f"{frames.n_frames} frames of {frames.vertices.shape[1]} vertices in {seconds:.2f} s")

    out = work / args.out
    if not usd_available():
        print("usd-core is not installed (pip install 'sparsedeform[usd]'): writing .npz instead")
        out = out.with_suffix(".npz")
    sd.save_animation(out, frames)
    print(f"-> {out}")


if __name__ == "__main__":
    main()
