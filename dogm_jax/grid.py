"""Grid specification and the grid frame.

The grid frame is the allo-centric frame of a sequence: a fixed SE(2) pose in the world (the ego
pose at the sequence's first input frame), with x pointing along the ego heading ("up" in images)
and y to the ego's left. A `GridSpec` covers the rectangle
``x in (x_min_m, x_max_m], y in (y_min_m, y_max_m]`` of that frame with square cells (the far
and left edges belong to the grid, since cells are counted from them).

Cell layout (the image convention used throughout the project):

* row 0 is the far edge (``x = x_max_m``), rows grow backwards (decreasing x);
* column 0 is the left edge (``y = y_max_m``), columns grow to the right (decreasing y).

So an ``(H, W)`` array indexed ``[row, col]`` shows the scene heading-up, as in the paper's figures.
Cells are flattened row-major: ``flat = row * W + col``.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from dogm_jax.checks import check_fields, number
from dogm_jax.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class GridSpec:
    """A rectangular grid in the (allo-centric) grid frame.

    Attributes:
      x_min_m, x_max_m: extent along the heading axis, metres (x_min behind, x_max ahead).
      y_min_m, y_max_m: lateral extent, metres (y_max is the left edge).
      resolution_m: cell edge length, metres.

    Hashable and immutable, so it can be a static argument of jitted functions.
    """

    x_min_m: float = -10.0
    x_max_m: float = 50.0
    y_min_m: float = -30.0
    y_max_m: float = 30.0
    resolution_m: float = 0.1

    def __post_init__(self):
        extent = number()
        check_fields(self, {"x_min_m": extent, "x_max_m": extent, "y_min_m": extent, "y_max_m": extent,
                            "resolution_m": number(0, lo_open=True)})
        for name in ("x_min_m", "x_max_m", "y_min_m", "y_max_m", "resolution_m"):
            object.__setattr__(self, name, float(getattr(self, name)))
        for lo, hi in (("x_min_m", "x_max_m"), ("y_min_m", "y_max_m")):
            if getattr(self, hi) <= getattr(self, lo):
                raise ConfigError(f"GridSpec.{hi} must be greater than GridSpec.{lo}")
            cells = (getattr(self, hi) - getattr(self, lo)) / self.resolution_m
            if abs(cells - round(cells)) > 1e-6:
                raise ConfigError(
                    f"GridSpec extent {lo}..{hi} ({getattr(self, hi) - getattr(self, lo)} m) is not a "
                    f"whole number of cells of {self.resolution_m} m; adjust the extent or the resolution"
                )

    @classmethod
    def paper(cls) -> "GridSpec":
        """The paper's grid: 60 x 60 m at 0.1 m, 10 m behind / 50 m ahead, +-30 m lateral (600x600)."""
        return cls(-10.0, 50.0, -30.0, 30.0, 0.1)

    @classmethod
    def ahead(cls, behind_m: float, ahead_m: float, half_width_m: float, resolution_m: float) -> "GridSpec":
        """A grid ``behind_m`` behind and ``ahead_m`` ahead of the frame origin, ``+-half_width_m`` wide."""
        return cls(-behind_m, ahead_m, -half_width_m, half_width_m, resolution_m)

    @property
    def rows(self) -> int:
        """Number of rows H (along x)."""
        return int(round((self.x_max_m - self.x_min_m) / self.resolution_m))

    @property
    def cols(self) -> int:
        """Number of columns W (along y)."""
        return int(round((self.y_max_m - self.y_min_m) / self.resolution_m))

    @property
    def shape(self) -> tuple[int, int]:
        """``(H, W)``."""
        return (self.rows, self.cols)

    @property
    def num_cells(self) -> int:
        return self.rows * self.cols

    def cell_of(self, xy):
        """Continuous cell coordinates of points.

        Args:
          xy: ``(..., 2)`` points in the grid frame, metres.
        Returns:
          ``(row_f, col_f)``, each ``(...)`` float: ``floor`` gives the cell; a point is inside the
          grid iff ``0 <= row_f < H`` and ``0 <= col_f < W``. Non-finite input gives non-finite output.
        """
        row_f = (self.x_max_m - xy[..., 0]) / self.resolution_m
        col_f = (self.y_max_m - xy[..., 1]) / self.resolution_m
        return row_f, col_f

    def flat_index(self, xy):
        """Flat cell index of points and whether they are inside the grid.

        Args:
          xy: ``(..., 2)`` points in the grid frame (jax or numpy arrays).
        Returns:
          ``(index, inside)``: int32 ``(...)`` row-major flat index (0 where outside) and bool ``(...)``.
          The inside test is done in floating point before the integer cast, so huge or non-finite
          coordinates never overflow.
        """
        xp = jnp if not isinstance(xy, np.ndarray) else np
        row_f, col_f = self.cell_of(xy)
        inside = (row_f >= 0) & (row_f < self.rows) & (col_f >= 0) & (col_f < self.cols)
        row = xp.where(inside, xp.floor(row_f), 0).astype(xp.int32)
        col = xp.where(inside, xp.floor(col_f), 0).astype(xp.int32)
        return row * self.cols + col, inside

    def cell_centers(self, xp=jnp):
        """Cell centre coordinates as two broadcastable arrays.

        Returns:
          ``(x, y)`` with shapes ``(H, 1)`` and ``(1, W)``, metres in the grid frame.
        """
        rows = xp.arange(self.rows, dtype=xp.float32)[:, None]
        cols = xp.arange(self.cols, dtype=xp.float32)[None, :]
        x = xp.float32(self.x_max_m) - (rows + 0.5) * xp.float32(self.resolution_m)
        y = xp.float32(self.y_max_m) - (cols + 0.5) * xp.float32(self.resolution_m)
        return x, y

    def flat_to_center(self, flat, xp=jnp):
        """Centre ``(..., 2)`` of flat cell indices ``(...)``."""
        row = flat // self.cols
        col = flat % self.cols
        x = self.x_max_m - (row + 0.5) * self.resolution_m
        y = self.y_max_m - (col + 0.5) * self.resolution_m
        return xp.stack([x, y], axis=-1).astype(xp.float32)

    def extent_imshow(self) -> tuple[float, float, float, float]:
        """``(left, right, bottom, top)`` in lateral/forward metres for ``matplotlib.imshow``.

        The horizontal image axis shows ``-y`` (metres to the right), the vertical one ``x``.
        """
        return (-self.y_max_m, -self.y_min_m, self.x_min_m, self.x_max_m)
