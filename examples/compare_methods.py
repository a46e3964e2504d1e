"""Leave-one-out comparison of methods, with a plot of the per-example errors.

    python examples/compare_methods.py [EXAMPLES] [--methods geometry-stretch,local,global,ridge,rbf]

EXAMPLES is an example set (.npz, mesh folder); default: the small demo hand, or the shared
horse set with ``--shared`` when ../shared/data is there. Each method is trained on all
examples but one and predicts the one held out from its controls (the paper's Table 2
error: RMS vertex distance after rigid alignment over the largest bounding-box side).
The plot needs matplotlib (``pip install matplotlib``) and is skipped without it.
"""

import argparse
from pathlib import Path

import sparsedeform as sd
from _demo_data import small_hand

SHARED = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "horse-poses.npz"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("examples", nargs="?", help="example set (default: the small demo hand)")
    ap.add_argument("--shared", action="store_true", help="use ../shared/data/horse-poses.npz when present")
    ap.add_argument("--methods", default="geometry-stretch,local,global,ridge,rbf",
                    help=f"comma-separated, of: {', '.join(sd.METHODS)}")
    ap.add_argument("--work", default="example-output", help="folder for the outputs")
    args = ap.parse_args()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)

    if args.examples:
        path = Path(args.examples)
    elif args.shared and SHARED.is_file():
        path = SHARED
    else:
        if args.shared:
            print(f"{SHARED} is not there: using the small demo hand")
        path = small_hand(work) / "examples.npz"
    examples = sd.load_examples(path)
    print(f"{path}: {examples.n_frames} examples, {examples.n_vertices} vertices")

    results = {}
    for method in args.methods.split(","):
        r = sd.crossval(examples, method=method)
        results[method] = r
        print(f"{method:>18}: mean {r.mean_rms:.4f}  max {r.rms.max():.4f}")

    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib is not installed: skipping the plot")
        return
    fig, ax = plt.subplots(figsize=(7, 4))
    for method, r in results.items():
        ax.plot(r.frames, r.rms, marker="o", label=f"{method} ({r.mean_rms:.4f})")
    ax.set_xlabel("held-out example")
    ax.set_ylabel("Table 2 error (RMS / bbox side)")
    ax.set_title(f"leave-one-out on {path.name}")
    ax.legend()
    fig.tight_layout()
    fig.savefig(work / "methods.png", dpi=120)
    print(f"plot -> {work / 'methods.png'}")


if __name__ == "__main__":
    main()
