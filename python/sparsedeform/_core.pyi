"""Type stubs of the Rust extension ``sparsedeform._core`` (thin bindings of the core crate)."""

from typing import Optional, Sequence

import numpy as np
import numpy.typing as npt

__version__: str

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
    def farthest_points(self, n: int, start: Optional[int] = None) -> npt.NDArray[np.int64]: ...
