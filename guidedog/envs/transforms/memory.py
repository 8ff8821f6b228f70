"""A memory of where the dog has been this episode, observed as an egocentric patch of visit counts.

Why: a ``map_free`` dog (issue 15) fails by getting lost: every held-out failure of the recurrent policy is a
timeout, the dog turning where it has turned before. An LSTM must learn to remember the places it passed; this
transform remembers them for it, as odometry would: the counts live on a grid of the episode's own start frame
(positions relative to where the episode began: no map, no absolute position), and the policy sees only the
counts of the cells around it, in its own frame (ahead, left, ...). Trémaux's rule for mazes (take the passage
you have walked least) needs no more than that. The positions are the simulator's, so this is drift-free
odometry; a real robot's would drift.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.transforms import Transform

from guidedog.envs.transforms._common import as_float32, check_distance, register_state, require, reset_mask


class VisitMemory(Transform):
    """``out_key`` = the ``patch x patch`` visit counts around the robot (flattened, row by row from ahead to
    behind, left to right), each ``min(count, cap) / cap``; a count is the macro-steps the robot ended in that
    ``cell``-metre square of its episode's grid (``size x size`` squares centred on the episode's start, so
    ``size * cell`` metres across; outside it: 0). ``count_key``: the count of the square it stands in (0 off
    the grid), for :class:`~guidedog.envs.transforms.NoveltyReward`.

    The counts and the start (``state_key``, ``origin_key``) live in the tensordict, registered as state (the
    pattern of :class:`~guidedog.envs.transforms.EpisodeStatistics`): partial resets, collectors and checkpoints
    of the collector's carried tensordict need no hidden state. ``_reset`` restarts only the sub-envs in the
    "_reset" mask.
    """

    def __init__(self, patch: int = 7, cell: float = 0.5, size: int = 48, cap: int = 8, *,
                 gps_key: NestedKey = "gps", heading_key: NestedKey = "heading",
                 out_key: NestedKey = "visit_memory", state_key: NestedKey = "visit_counts",
                 origin_key: NestedKey = "visit_origin", count_key: NestedKey = "visit_count",
                 reset_key: NestedKey = "_reset"):
        if patch < 1 or patch % 2 == 0:
            raise ValueError(f"patch must be an odd number of cells >= 1, got {patch}")
        if size < patch:
            raise ValueError(f"size ({size} cells) must be at least patch ({patch})")
        if not 1 <= cap <= 255:
            raise ValueError(f"cap must be in [1, 255] (counts are uint8), got {cap}")
        if check_distance("cell", cell) == 0:
            raise ValueError("cell must be > 0 metres")
        super().__init__(in_keys=[gps_key, heading_key], out_keys=[out_key, state_key, origin_key, count_key])
        self.patch, self.cell, self.size, self.cap = int(patch), float(cell), int(size), int(cap)
        self.gps_key, self.heading_key = gps_key, heading_key
        self.out_key, self.state_key, self.origin_key, self.reset_key = out_key, state_key, origin_key, reset_key
        self.count_key = count_key
        half = self.patch // 2
        ahead, left = torch.meshgrid(torch.arange(half, -half - 1, -1.0), torch.arange(half, -half - 1, -1.0),
                                     indexing="ij")  # row 0 is furthest ahead, column 0 furthest left
        self._offsets = torch.stack([ahead.reshape(-1), left.reshape(-1)], dim=-1) * self.cell  # (K*K, 2) robot frame

    def _index(self, xy: torch.Tensor, origin: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The flat grid index of each position (..., 2) and whether it lies on the grid."""
        ij = torch.floor((xy - origin) / self.cell).long() + self.size // 2
        inside = ((ij >= 0) & (ij < self.size)).all(-1)
        ij = ij.clamp(0, self.size - 1)
        return ij[..., 0] * self.size + ij[..., 1], inside

    def _patch(self, counts: torch.Tensor, xy: torch.Tensor, heading: torch.Tensor, origin: torch.Tensor):
        cos, sin = heading[:, :1], heading[:, 1:2]
        fx, fy = self._offsets[:, 0].to(xy.device), self._offsets[:, 1].to(xy.device)
        points = xy[:, None, :] + torch.stack([cos * fx - sin * fy, sin * fx + cos * fy], dim=-1)  # (N, K*K, 2)
        index, inside = self._index(points, origin[:, None, :])
        seen = torch.gather(counts, 1, index).float().clamp(max=self.cap) / self.cap
        return torch.where(inside, seen, torch.zeros_like(seen))

    def _read(self, td: TensorDictBase, where: str):
        n = td.batch_size.numel()
        xy = as_float32(require(td, self.gps_key, self, where)).reshape(n, 2)
        heading = as_float32(require(td, self.heading_key, self, where)).reshape(n, 2)
        return xy, heading

    def _write(self, td: TensorDictBase, counts, origin, xy, heading, visiting) -> TensorDictBase:
        """Count the square each robot with ``visiting`` (N,) stands in (once, on the grid), then write the
        counts, the start, the patch and the present square's count."""
        batch, rows = td.batch_size, torch.arange(counts.shape[0], device=counts.device)
        index, inside = self._index(xy, origin)
        here = counts[rows, index].long() + (inside & visiting).long()
        counts = counts.clone()
        counts[rows, index] = here.clamp(max=255).to(counts.dtype)
        td.set(self.state_key, counts.reshape(*batch, -1))
        td.set(self.origin_key, origin.reshape(*batch, 2))
        td.set(self.out_key, self._patch(counts, xy, heading, origin).reshape(*batch, -1))
        td.set(self.count_key, (counts[rows, index].float() * inside).reshape(*batch, 1))
        return td

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        xy, heading = self._read(tensordict_reset, "reset tensordict")
        n = xy.shape[0]
        counts = torch.zeros(n, self.size * self.size, dtype=torch.uint8, device=xy.device)
        origin, fresh = xy, torch.ones(n, dtype=torch.bool, device=xy.device)
        previous = None if tensordict is None else tensordict.get(self.state_key, None)
        if previous is not None:  # only the sub-envs in the "_reset" mask start again
            fresh = reset_mask(tensordict, self.reset_key, torch.Size((*tensordict_reset.batch_size, 1))).reshape(n)
            counts = torch.where(fresh[:, None], counts, previous.reshape(n, -1))
            origin = torch.where(fresh[:, None], xy, tensordict.get(self.origin_key).reshape(n, 2).to(xy.dtype))
        return self._write(tensordict_reset, counts, origin, xy, heading, fresh)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        xy, heading = self._read(next_tensordict, "next tensordict")
        n = xy.shape[0]
        counts = require(tensordict, self.state_key, self, "pre-step tensordict").reshape(n, -1)
        origin = require(tensordict, self.origin_key, self, "pre-step tensordict").reshape(n, 2).to(xy.dtype)
        return self._write(next_tensordict, counts, origin, xy, heading, torch.ones(n, dtype=torch.bool))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise NotImplementedError("VisitMemory accumulates along an episode inside env.step/reset; read the "
                                  f"{self.out_key!r} entries of the collected data instead")

    def _specs(self, batch: torch.Size, device) -> dict:
        cells = self.size * self.size
        return {self.state_key: Bounded(0, 255, shape=(*batch, cells), dtype=torch.uint8, device=device),
                self.origin_key: Unbounded(shape=(*batch, 2), dtype=torch.float32, device=device)}

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        batch, device = observation_spec.shape, observation_spec.device
        observation_spec[self.out_key] = Bounded(0.0, 1.0, shape=(*batch, self.patch * self.patch),
                                                 dtype=torch.float32, device=device)
        for key, spec in self._specs(batch, device).items():
            observation_spec[key] = spec
        observation_spec[self.count_key] = Unbounded(shape=(*batch, 1), dtype=torch.float32, device=device)
        return observation_spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        return register_state(input_spec, self._specs(input_spec.shape, input_spec.device))

    def __repr__(self) -> str:
        return f"{type(self).__name__}(patch={self.patch}, cell={self.cell}, size={self.size}, cap={self.cap})"
