"""sparsedeform: detail-preserving controllable deformation from sparse examples.

Learn a controllable deformation model of a mesh from a handful of example poses and
synthesise new poses from a few control points (Huang et al., IEEE TVCG, after Feng, Kim &
Yu 2008 and James & Twigg 2005). The numerics live in a Rust core (``sparsedeform._core``);
this package holds the public API, the file formats, the CLI and the built-in demo data.
"""

from __future__ import annotations

from . import _startup

_startup.defer_interrupts()  # delivered at the end of this file

from ._core import __version__  # noqa: E402
from .errors import FormatError, InputError, NumericalError, SparseDeformError
from .formats import (
    ExampleSet,
    Track,
    load_controls,
    load_examples,
    load_mesh,
    load_track,
    save_controls,
    save_examples,
    save_mesh,
    save_mesh_sequence,
    save_track,
)
from .geometry import (
    Geodesic,
    Mesh,
    RigidTransform,
    align_frames,
    loop_subdivide,
    rigid_align,
    rms_error,
    suggest_controls,
    vertex_normals,
)
from .model import DEFAULT_METHOD, METHODS, Model
from .evaluation import CrossvalResult, crossval
from .details import DETAIL_MODES
from .detail_evaluation import DetailCrossvalResult, crossval_details
from .synthesis import save_frames, synthesize_track
from .bench import run_bench
from .skeleton import IkResult, Skeleton, save_skeleton, suggest_skeleton
from .animation import Animation, CaptureSettings, save_animation
from . import tracks
from .demo import run_demo
from .registration import Registration, load_markers, register, retile, save_markers

__all__ = [
    "__version__",
    "SparseDeformError", "InputError", "FormatError", "NumericalError",
    "ExampleSet", "Track", "load_examples", "save_examples", "load_controls", "save_controls",
    "load_track", "save_track", "load_mesh", "save_mesh", "save_mesh_sequence",
    "Mesh", "RigidTransform", "Geodesic", "align_frames", "loop_subdivide", "rigid_align",
    "rms_error", "suggest_controls", "vertex_normals",
    "Model", "METHODS", "DEFAULT_METHOD", "crossval", "CrossvalResult",
    "synthesize_track", "save_frames", "run_bench", "run_demo",
    "generate_hand",
    "Skeleton", "IkResult", "suggest_skeleton", "save_skeleton", "Animation", "CaptureSettings", "save_animation", "tracks",
    "register", "Registration", "retile", "load_markers", "save_markers",
    "DETAIL_MODES", "crossval_details", "DetailCrossvalResult",
]


def generate_hand(out_dir=None, *, seed: int = 0, resolution: str = "default", n_track_frames: int = 120,
                  subdivisions: int = 1):
    """Generate the built-in demo hand: 14 example poses, details, a skeleton, a test track and its truth.

    Deterministic for a seed. Imports the generator (scipy, scikit-image) only when called,
    so ``import sparsedeform`` stays fast; the generator itself is
    ``sparsedeform.hand.generate_hand``.

    Parameters
    ----------
    out_dir : str or os.PathLike, optional
        Folder to write ``examples.npz``, ``details.npz``, ``skeleton.json``, ``track.npz``,
        ``truth.npz`` and ``README.txt`` into (created if missing). Nothing is written when None.
    seed : int
        Non-negative seed of the example-pose jitter, the crease variations and the test track.
    resolution : {"default", "small"}
        ``"default"``: a low-res mesh of 12,610 vertices; ``"small"``: 2,880, for fast tests.
    n_track_frames : int
        Frames of the test track (at 30 fps), at least 2.
    subdivisions : {1, 2}
        Loop subdivision levels from the low-res to the high-res mesh.

    Returns
    -------
    sparsedeform.hand.HandData
        Every array of the files, plus the generator's bone transforms, weights and joint angles.
    """
    from .hand import generate_hand as _generate

    return _generate(out_dir, seed=seed, resolution=resolution, n_track_frames=n_track_frames,
                     subdivisions=subdivisions)


_startup.deliver_interrupts()
