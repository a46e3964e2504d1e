"""Register raw scans of any topology to a template, then train on the registered poses.

    python examples/register_scans.py [TEMPLATE SCAN... --markers DIR] [--work DIR]

Each scan needs a marker file DIR/SCAN_STEM.csv with lines ``template_vertex,x,y,z`` (a
template vertex and where it lies on that scan). Without arguments the script makes its own
scans first: three poses of the small demo hand, each re-meshed independently (quadric
simplification to 60% of the vertices, then jitter), with 40 markers at their true places,
and at the end it compares the registered poses with the truth.
"""

import argparse
from pathlib import Path

import numpy as np

import sparsedeform as sd
from _demo_data import small_hand
from sparsedeform.registration_eval import simulate_scan, spread_vertices


def make_scans(hand: Path, work: Path):
    """Template, scan files and marker folder from the demo hand; and the true poses."""
    examples = sd.load_examples(hand / "examples.npz")
    template = work / "template.ply"
    sd.save_mesh(template, examples.vertices[0], examples.faces)
    markers = work / "markers"
    markers.mkdir(exist_ok=True)
    marker_vertices = spread_vertices(examples.vertices[0], 40)
    scans, truth = [], []
    for i in (3, 7, 11):
        v, f = simulate_scan(examples.vertices[i], examples.faces, keep=0.6, jitter=0.1, seed=i)
        scan = work / f"scan{i}.ply"
        sd.save_mesh(scan, v, f)
        sd.save_markers(markers / f"scan{i}.csv", marker_vertices, examples.vertices[i][marker_vertices])
        scans.append(scan)
        truth.append(examples.vertices[i])
    return template, scans, markers, truth


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("meshes", nargs="*", metavar="TEMPLATE SCAN")
    ap.add_argument("--markers", help="folder of marker files SCAN_STEM.csv")
    ap.add_argument("--work", default="example-output", help="folder for the outputs")
    args = ap.parse_args()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    truth = None
    if args.meshes:
        if len(args.meshes) < 2 or not args.markers:
            ap.error("give TEMPLATE SCAN... --markers DIR, or nothing for the built-in scans")
        template, scans, markers = Path(args.meshes[0]), [Path(s) for s in args.meshes[1:]], Path(args.markers)
    else:
        template, scans, markers, truth = make_scans(small_hand(work), work)

    reg = sd.register(template, scans, markers)  # the template pose is the first example
    sd.save_examples(work / "registered.npz", reg.examples)
    for e in reg.errors:
        print(f"{e['name']}: {e['matched']:.0%} of the vertices matched, distance to the scan "
              f"{e['rms_distance']:.5f} of the bbox side, {e['seconds']:.1f} s")
    print(f"{reg.examples.n_frames} registered examples -> {work / 'registered.npz'}")

    if truth is not None:  # the registered poses against the true ones (Table 2 error)
        rest = reg.examples.vertices[0]
        for name, got, want in zip(reg.examples.names[1:], reg.examples.vertices[1:], truth):
            aligned = sd.align_frames(np.stack([want, got]))[0][1]
            print(f"{name}: error against the true pose {sd.rms_error(aligned, want, rest):.4f}")

    model = sd.Model.fit(reg.examples, controls=sd.suggest_controls(reg.examples.vertices[0], reg.examples.faces, 12),
                         align=False)
    print(f"trained {model.method} on the registered poses: {model.n_bones} bones")


if __name__ == "__main__":
    main()
