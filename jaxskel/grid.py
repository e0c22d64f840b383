"""Voxel grid spec: shape, voxel size and origin, and index <-> world conversions.

The origin is the minimum corner of voxel (0, 0, 0); voxel (i, j, k) has its centre at
``origin + (index + 0.5) * voxel_size``. World units are metres, z up.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import cast

import numpy as np
from jaxtyping import Float, Int

from jaxskel.errors import InputError

# The paper's grid (§4.1): 96 x 96 x 128 voxels of about 15 mm, 1.44 x 1.44 x 1.92 m.
PAPER_SHAPE = (96, 96, 128)
PAPER_VOXEL_SIZE = 0.015

#: The 26 neighbour offsets of a voxel (or of a block of voxels), (26, 3).
NEIGHBOURS_26 = np.array(
    [(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1) if (i, j, k) != (0, 0, 0)]
)


def _is_real(value) -> bool:
    # bool is an int to Python, but True is no voxel count or size.
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def _three(values) -> tuple | None:
    """``values`` as a tuple of three real numbers; None when it is not one."""
    if not isinstance(values, (tuple, list, np.ndarray)):
        return None
    values = tuple(values)
    if len(values) != 3 or not all(_is_real(v) for v in values):
        return None
    return values


@dataclasses.dataclass(frozen=True)
class GridSpec:
    """A regular voxel grid. ``shape`` is (X, Y, Z); ``voxel_size`` in metres; ``origin`` the min corner."""

    shape: tuple[int, int, int] = PAPER_SHAPE
    voxel_size: float = PAPER_VOXEL_SIZE
    origin: tuple[float, float, float] = (-0.72, -0.72, 0.0)

    def __post_init__(self):
        shape = _three(self.shape)
        if shape is None or not all(math.isfinite(s) and s == int(s) and s > 0 for s in shape):
            raise InputError(f"GridSpec.shape: expected three positive integers, got {self.shape!r}")
        if not (_is_real(self.voxel_size) and math.isfinite(self.voxel_size) and self.voxel_size > 0):
            raise InputError(
                f"GridSpec.voxel_size: expected a positive finite number of metres, got {self.voxel_size!r}"
            )
        origin = _three(self.origin)
        if origin is None or not all(math.isfinite(o) for o in origin):
            raise InputError(f"GridSpec.origin: expected three finite numbers of metres, got {self.origin!r}")
        object.__setattr__(self, "shape", tuple(int(s) for s in shape))
        object.__setattr__(self, "voxel_size", float(self.voxel_size))
        object.__setattr__(self, "origin", tuple(float(o) for o in origin))

    @property
    def extent(self) -> tuple[float, float, float]:
        """Side lengths in metres."""
        return cast("tuple[float, float, float]", tuple(s * self.voxel_size for s in self.shape))

    @property
    def n_voxels(self) -> int:
        return int(np.prod(self.shape))

    def with_origin(self, origin) -> GridSpec:
        return dataclasses.replace(self, origin=cast("tuple[float, float, float]", tuple(float(o) for o in origin)))

    def centered_at(self, center_xy, floor_z: float = 0.0) -> GridSpec:
        """The same grid placed with its xy centre at ``center_xy`` and its bottom at ``floor_z``."""
        ex, ey, _ = self.extent
        return self.with_origin((center_xy[0] - ex / 2, center_xy[1] - ey / 2, floor_z))

    def index_to_world(
        self, index: Int[np.ndarray, "*batch 3"] | Float[np.ndarray, "*batch 3"]
    ) -> Float[np.ndarray, "*batch 3"]:
        """Voxel index (integer or fractional) -> world position of that voxel's centre."""
        return np.asarray(self.origin) + (np.asarray(index, dtype=np.float64) + 0.5) * self.voxel_size

    def world_to_index(self, points: Float[np.ndarray, "*batch 3"]) -> Int[np.ndarray, "*batch 3"]:
        """World position -> index of the voxel containing it (may lie outside the grid)."""
        return np.floor((np.asarray(points, dtype=np.float64) - np.asarray(self.origin)) / self.voxel_size).astype(
            np.int64
        )

    def contains_index(self, index: Int[np.ndarray, "*batch 3"]) -> np.ndarray:
        index = np.asarray(index)
        return np.all((index >= 0) & (index < np.asarray(self.shape)), axis=-1)

    def centers(self) -> Float[np.ndarray, "X Y Z 3"]:
        """World positions of all voxel centres (float64)."""
        axes = [self.origin[a] + (np.arange(self.shape[a]) + 0.5) * self.voxel_size for a in range(3)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
