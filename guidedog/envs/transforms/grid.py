"""Position + heading -> a discrete grid state, for tabular Q-learning (and the hybrid agent's table)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Categorical, Composite

from guidedog.envs.layout import Layout
from guidedog.envs.transforms._common import DerivedObservation, as_float32, check_distance, require, require_spec

__all__ = ["GridDiscretisation"]


class GridDiscretisation(DerivedObservation):
    """Position + heading -> grid cell, heading bin and one flat discrete state, for tabular Q-learning.

    Writes "cell" ``(*B, 2)`` int64 (row, col) with the convention of :meth:`Layout.world_to_cell` (x right =
    increasing column, y up = decreasing row, clipped to the grid), "heading_bin" ``(*B, 1)`` int64 (bin 0 is
    centred on heading 0 = +x, bins go counter-clockwise) and "state" ``(*B,)`` int64
    ``(row * cols + col) * heading_bins + heading_bin``, so a Q-table ``(num_states, num_actions)`` indexed by
    "state" gives ``(*B, num_actions)`` action values directly.

    With ``obstacle_range > 0`` the state also says whether anything is ahead: the LiDAR ("lidar", beam 0
    straight ahead, counter-clockwise) has a return within ``obstacle_range`` metres inside ``obstacle_arc`` radians
    either side of the heading. That bit is "obstacle_ahead" ``(*B, 1)`` bool and the state's lowest digit,
    ``grid state * 2 + bit``, so the table doubles. Why: the cell and heading cannot see a pedestrian standing in
    the way, so one table entry must serve both "clear" and "blocked" and its argmax stalls or walks into it; the
    thesis's own state had each cell's occupancy from sensing.

    "heading" is ``(cos yaw, sin yaw)``; a last dimension of 1 is read as the yaw angle in radians. A NaN
    position (a broken simulation, whose episode is ending anyway) maps to the arena centre rather than
    to an invalid index. Positions and headings are read at float32 precision (``as_float32``).
    """

    def __init__(
        self,
        shape: tuple[int, int] = (20, 20),
        cell_size: float = 0.5,
        heading_bins: int = 8,
        in_keys: Sequence[NestedKey] = ("gps", "heading"),
        out_keys: Sequence[NestedKey] = ("cell", "heading_bin", "state"),
        obstacle_range: float = 0.0,
        obstacle_arc: float = math.radians(30.0),
        lidar_key: NestedKey = "lidar",
        obstacle_key: NestedKey = "obstacle_ahead",
    ):
        rows, cols = (int(v) for v in shape)
        if rows < 1 or cols < 1:
            raise ValueError(f"grid shape must be positive, got {shape}")
        if not cell_size > 0:
            raise ValueError(f"cell_size must be > 0, got {cell_size}")
        if int(heading_bins) != heading_bins or heading_bins < 1:
            raise ValueError(f"heading_bins must be a positive int, got {heading_bins!r}")
        # A sequence of keys (a tuple here is a sequence, not one nested key: the arity is fixed).
        in_keys = [in_keys] if isinstance(in_keys, str) else list(in_keys)
        out_keys = [out_keys] if isinstance(out_keys, str) else list(out_keys)
        if len(in_keys) != 2 or len(out_keys) != 3:
            raise ValueError(
                f"GridDiscretisation takes in_keys (position, heading) and out_keys (cell, heading_bin, state); "
                f"got {in_keys} and {out_keys}"
            )
        if not 0 <= obstacle_arc <= math.pi:
            raise ValueError(f"obstacle_arc must be in [0, pi] radians, got {obstacle_arc}")
        self.obstacle_range = check_distance("obstacle_range", obstacle_range)  # 0: off
        self.obstacle_arc = float(obstacle_arc)
        if self.obstacle_range:
            in_keys, out_keys = [*in_keys, lidar_key], [*out_keys, obstacle_key]
        super().__init__(in_keys=in_keys, out_keys=out_keys)
        self.shape = (rows, cols)
        self.cell_size = float(cell_size)
        self.heading_bins = int(heading_bins)

    @classmethod
    def from_layout(cls, layout: Layout, heading_bins: int = 8, subdivisions: int = 1, **kwargs) -> GridDiscretisation:
        """The grid of ``layout`` (its shape and cell size), each cell split ``subdivisions`` times per side (a finer
        state aliases less: fewer positions share a state whose best action differs)."""
        if int(subdivisions) != subdivisions or subdivisions < 1:
            raise ValueError(f"subdivisions must be a positive int, got {subdivisions!r}")
        rows, cols = layout.shape
        return cls(shape=(rows * subdivisions, cols * subdivisions), cell_size=layout.cell_size / subdivisions,
                   heading_bins=heading_bins, **kwargs)

    @property
    def num_states(self) -> int:
        """Number of discrete states: rows * cols * heading_bins, twice that with the obstacle bit (the Q-table's
        first dimension)."""
        return self.shape[0] * self.shape[1] * self.heading_bins * (2 if self.obstacle_range else 1)

    # ------------------------------------------------------------------ maths
    def cell(self, xy: torch.Tensor) -> torch.Tensor:
        """World ``(..., 2)`` positions -> ``(..., 2)`` int64 (row, col), clipped to the grid."""
        rows, cols = self.shape
        xy = torch.nan_to_num(as_float32(xy).to(torch.float64), nan=0.0)
        col = torch.floor((xy[..., 0] + cols * self.cell_size / 2) / self.cell_size).clamp(0, cols - 1)
        row = torch.floor((rows * self.cell_size / 2 - xy[..., 1]) / self.cell_size).clamp(0, rows - 1)
        return torch.stack([row, col], dim=-1).to(torch.int64)

    def heading_bin(self, heading: torch.Tensor) -> torch.Tensor:
        """``(..., 2)`` (cos, sin) or ``(..., 1)`` yaw -> ``(..., 1)`` int64 bin, bin 0 centred on +x."""
        heading = as_float32(heading).to(torch.float64)
        if heading.shape[-1] == 2:
            yaw = torch.atan2(heading[..., 1:2], heading[..., 0:1])
        elif heading.shape[-1] == 1:
            yaw = heading
        else:
            raise ValueError(f"heading must be (..., 2) (cos, sin) or (..., 1) yaw, got shape {tuple(heading.shape)}")
        width = 2 * math.pi / self.heading_bins
        bins = torch.floor(torch.nan_to_num(yaw, nan=0.0) / width + 0.5)
        return torch.remainder(bins, self.heading_bins).to(torch.int64)

    def obstacle_ahead(self, lidar: torch.Tensor) -> torch.Tensor:
        """``(..., num_beams)`` ranges -> ``(..., 1)`` bool: a return within obstacle_range inside the front arc."""
        n = lidar.shape[-1]
        bearing = torch.remainder(torch.arange(n, dtype=torch.float64) * (2 * math.pi / n) + math.pi, 2 * math.pi)
        front = (bearing - math.pi).abs() <= self.obstacle_arc + 1e-9
        ranges = torch.nan_to_num(lidar.to(torch.float64), nan=math.inf)[..., front.to(lidar.device)]
        return (ranges < self.obstacle_range).any(dim=-1, keepdim=True)

    def encode(self, cell: torch.Tensor, heading_bin: torch.Tensor, blocked: torch.Tensor | None = None
               ) -> torch.Tensor:
        """(row, col) ``(..., 2)``, bin ``(..., 1)`` and, with the obstacle bit, ``(..., 1)`` bool -> flat state
        ``(...,)``."""
        state = (cell[..., 0] * self.shape[1] + cell[..., 1]) * self.heading_bins + heading_bin[..., 0]
        if self.obstacle_range:
            if blocked is None:
                raise ValueError("this grid state has the obstacle bit (obstacle_range > 0): encode needs blocked")
            state = state * 2 + blocked[..., 0].to(torch.int64)
        return state

    def decode(self, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Flat state ``(...,)`` -> ((row, col) ``(..., 2)``, bin ``(..., 1)``), e.g. to draw a Q-table (the obstacle
        bit, if any, is ``state % 2``)."""
        state = torch.as_tensor(state)
        if self.obstacle_range:
            state = torch.div(state, 2, rounding_mode="floor")
        heading_bin = torch.remainder(state, self.heading_bins)
        flat_cell = torch.div(state, self.heading_bins, rounding_mode="floor")
        cols = self.shape[1]
        cell = torch.stack([torch.div(flat_cell, cols, rounding_mode="floor"), torch.remainder(flat_cell, cols)], -1)
        return cell, heading_bin[..., None]

    # ------------------------------------------------------------------ TorchRL hooks
    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        pos_key, heading_key = self.in_keys[:2]
        cell_key, bin_key, state_key = self.out_keys[:3]
        xy = require(next_tensordict, pos_key, self, "tensordict")
        heading = require(next_tensordict, heading_key, self, "tensordict")
        cell = self.cell(xy)
        heading_bin = self.heading_bin(heading)
        blocked = None
        if self.obstacle_range:
            blocked = self.obstacle_ahead(require(next_tensordict, self.in_keys[2], self, "tensordict"))
            next_tensordict.set(self.out_keys[3], blocked)
        next_tensordict.set(cell_key, cell)
        next_tensordict.set(bin_key, heading_bin)
        next_tensordict.set(state_key, self.encode(cell, heading_bin, blocked))
        return next_tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for key in self.in_keys:
            require_spec(observation_spec, key, self)
        batch, device = observation_spec.shape, observation_spec.device
        rows, cols = self.shape
        cell_key, bin_key, state_key = self.out_keys[:3]
        if self.obstacle_range:
            observation_spec[self.out_keys[3]] = Categorical(2, shape=(*batch, 1), dtype=torch.bool, device=device)
        observation_spec[cell_key] = Bounded(
            low=torch.zeros((*batch, 2), dtype=torch.int64),
            high=torch.tensor([rows - 1, cols - 1], dtype=torch.int64).expand(*batch, 2).clone(),
            shape=(*batch, 2),
            dtype=torch.int64,
            device=device,
        )
        observation_spec[bin_key] = Categorical(self.heading_bins, shape=(*batch, 1), dtype=torch.int64, device=device)
        observation_spec[state_key] = Categorical(self.num_states, shape=batch, dtype=torch.int64, device=device)
        return observation_spec

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(shape={self.shape}, cell_size={self.cell_size}, heading_bins={self.heading_bins}, "
            f"obstacle_range={self.obstacle_range}, num_states={self.num_states})"
        )
