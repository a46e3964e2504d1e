"""Type stubs of the Rust extension ``sparsedeform._core`` (thin bindings of the core crate)."""

from typing import Any, Optional, Sequence, TypedDict

import numpy as np
import numpy.typing as npt

__version__: str
"""The version of the package (and of its Rust core)."""

def validate_mesh(vertices: npt.NDArray[np.float64], faces: npt.NDArray[np.int64]) -> None: ...
def mesh_edges(vertices: npt.NDArray[np.float64], faces: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]: ...
def vertex_normals(
    vertices: npt.NDArray[np.float64], faces: npt.NDArray[np.int64], weighting: str = "angle"
) -> npt.NDArray[np.float64]: ...
def loop_subdivide(
    vertices: npt.NDArray[np.float64], faces: npt.NDArray[np.int64], levels: int
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int64]]: ...
def rigid_align(
    source: npt.NDArray[np.float64],
    target: npt.NDArray[np.float64],
    indices: Optional[Sequence[int]] = None,
    weights: Optional[npt.NDArray[np.float64]] = None,
    with_scale: bool = False,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], float]: ...
def rms_error(
    predicted: npt.NDArray[np.float64], truth: npt.NDArray[np.float64], reference: npt.NDArray[np.float64]
) -> float: ...

class Geodesic:
    def __init__(
        self, vertices: npt.NDArray[np.float64], faces: npt.NDArray[np.int64], time_factor: float = 1.0
    ) -> None: ...
    @property
    def n_vertices(self) -> int: ...
    def distance(self, sources: Sequence[int]) -> npt.NDArray[np.float64]: ...
    def edge_distance(self, sources: Sequence[int]) -> npt.NDArray[np.float64]: ...
    def farthest_points(self, n: int, start: Optional[int] = None) -> npt.NDArray[np.int64]: ...

METHODS: list[str]

class ModelOptions(TypedDict):
    """The large-scale training options of :meth:`Model.fit` (see ``sparsedeform.Model.fit``)."""
    method: str
    n_bones: Optional[int]
    kc: int
    kp: int
    beta: float
    max_influences: int
    refits: int
    sigma_scale: float
    translation_prior: float
    kcca_regularization: float
    kcca_width: float

class DetailOptions(TypedDict):
    """The fine-scale training options of :meth:`Model.fit_detailed`."""
    levels: int
    smooth_iterations: int
    smooth_lambda: float
    smooth_mu: float
    smooth_normal_only: bool
    detail_kcca_regularization: float
    detail_kcca_width: float
    max_ray_distance: float
    shrinkage: bool

class Model:
    @staticmethod
    def fit(
        examples: npt.NDArray[np.float64], faces: npt.NDArray[np.int64], controls: Sequence[int], reference: int,
        options: ModelOptions,
    ) -> "Model": ...
    def synthesize(self, controls: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]: ...
    def synthesize_batch(self, controls: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]: ...
    def synthesize_timed(self, controls: npt.NDArray[np.float64]) -> tuple[npt.NDArray[np.float64], dict[str, float]]: ...
    def to_bytes(self) -> bytes: ...
    @staticmethod
    def from_bytes(data: bytes) -> "Model": ...
    @property
    def method(self) -> str: ...
    @property
    def n_bones(self) -> int: ...
    @property
    def n_examples(self) -> int: ...
    @property
    def beta(self) -> float: ...
    @property
    def options(self) -> dict[str, float]: ...
    @property
    def rest(self) -> npt.NDArray[np.float64]: ...
    @property
    def faces(self) -> npt.NDArray[np.int64]: ...
    @property
    def controls(self) -> npt.NDArray[np.int64]: ...
    @property
    def face_bone(self) -> Optional[npt.NDArray[np.int64]]: ...
    @property
    def lbs_errors(self) -> Optional[npt.NDArray[np.float64]]: ...
    @property
    def weights(self) -> Optional[tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]]: ...
    @property
    def bone_inputs(self) -> Optional[list[list[int]]]: ...
    @property
    def example_controls(self) -> Optional[npt.NDArray[np.float64]]: ...
    def with_beta(self, beta: float) -> "Model": ...
    # ---- the fine-scale layer (§6.2)
    @staticmethod
    def fit_detailed(
        examples: npt.NDArray[np.float64], faces: npt.NDArray[np.int64], controls: list[int], reference: int,
        options: ModelOptions, details: DetailOptions,
        detail_vertices: Optional[list[npt.NDArray[np.float64]]] = None,
        detail_faces: Optional[list[npt.NDArray[np.int64]]] = None,
    ) -> "Model": ...
    def synthesize_detailed(self, controls: npt.NDArray[np.float64], mode: str) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]: ...
    def synthesize_detailed_batch(self, controls: npt.NDArray[np.float64], mode: str) -> npt.NDArray[np.float64]: ...
    def synthesize_detailed_timed(self, controls: npt.NDArray[np.float64], mode: str) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], dict[str, float]]: ...
    def rig_frames(self, controls: npt.NDArray[np.float64], mode: Optional[str] = None) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], Optional[npt.NDArray[np.float64]]]: ...
    def blend_shape_rig(self, mode: str, max_influences: Optional[int] = None) -> dict[str, Any]: ...
    @property
    def has_details(self) -> bool: ...
    @property
    def detailed_faces(self) -> Optional[npt.NDArray[np.int64]]: ...
    @property
    def detail_info(self) -> Optional[dict]: ...


class Skeleton:
    def __init__(
        self,
        names: Sequence[str],
        controls: Sequence[int],
        parents: Sequence[Optional[int]],
        end_effectors: Sequence[int],
        rest: npt.NDArray[np.float64],
        examples: Optional[npt.NDArray[np.float64]] = None,
    ) -> None: ...
    @property
    def has_prior(self) -> bool: ...
    @property
    def prior_choices(self) -> list[tuple[int, str, float, float]]: ...
    @property
    def n_controls(self) -> int: ...
    @property
    def end_effectors(self) -> list[int]: ...
    @property
    def internal_controls(self) -> list[int]: ...
    @property
    def scale(self) -> float: ...
    @property
    def rest(self) -> npt.NDArray[np.float64]: ...
    def solve(
        self, start: npt.NDArray[np.float64], targets: npt.NDArray[np.float64],
        damping: float, max_iterations: int, tolerance: float, method: str,
    ) -> tuple[npt.NDArray[np.float64], int, float]: ...
    def solve_sequence(
        self, start: npt.NDArray[np.float64], targets: npt.NDArray[np.float64],
        damping: float, max_iterations: int, tolerance: float, method: str,
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int64], npt.NDArray[np.float64]]: ...

# Scan registration (issue 7)
def mesh_defects(vertices: npt.NDArray[np.float64], faces: npt.NDArray[np.int64]) -> dict[str, Any]: ...
def laplacian_smoothing(vertices: npt.NDArray[np.float64], faces: npt.NDArray[np.int64], strength: float, steps: int) -> npt.NDArray[np.float64]: ...
def fit_defaults() -> dict[str, Any]: ...
def parse_track_csv(data: bytes) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.bool_], float, Optional[list[str]]]: ...
def parse_skeleton(data: bytes, n_controls: Optional[int] = None) -> tuple[list[tuple[str, int, Optional[int]]], list[int], Optional[list[str]]]: ...
def surface_distances(vertices: npt.NDArray[np.float64], faces: npt.NDArray[np.int64], points: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]: ...
class RegisterOptions(TypedDict):
    """The options of :func:`register_scan`: the keys of :func:`fit_defaults` and ``with_scale``."""
    with_scale: bool
    stiffness: list[float]
    marker_weight: float
    marker_rings: int
    marker_iterations: int
    graph_nodes: int
    graph_data: list[float]
    iterations: int
    tolerance: float
    max_normal_angle: float
    distance_rejection: float
    reject_boundary: bool
    point_to_plane: float
    marker_outlier: float
    start_shape: bool
    marker_stretch: float
    wrong_marker_factor: float

def register_scan(template_vertices: npt.NDArray[np.float64], template_faces: npt.NDArray[np.int64],
                  scan_vertices: npt.NDArray[np.float64], scan_faces: npt.NDArray[np.int64],
                  marker_vertices: list[int], marker_points: npt.NDArray[np.float64],
                  options: RegisterOptions) -> dict[str, Any]: ...

DETAIL_MODES: list[str]
def taubin_smooth(vertices: npt.NDArray[np.float64], faces: npt.NDArray[np.int64], fixed: list[int], iterations: int,
                  lambda_: float, mu: float, normal_only: bool) -> npt.NDArray[np.float64]: ...
