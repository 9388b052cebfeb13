"""Replay buffers: one ring per run, all rings of a pack in one preallocated storage.

Each run has its own ring of `(s, a, r, s', terminated)` with the action actually
sent, in [-1, 1]; a run's agents share that ring (Algorithm 1's one buffer). The
rings of all runs trained together live side by side in one set of arrays on the
device, so one step's transitions of every run go in with one write per field,
and every agent's mini-batch comes out with one gather per field: `[L, batch, ...]`.
Each run draws its mini-batch indices from its own generator, exactly as it would
alone.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import torch
from torch import Tensor


class Batch(NamedTuple):
    obs: Tensor  # [E, B, obs]
    act: Tensor  # [E, B, act]
    rew: Tensor  # [E, B, 1]
    next_obs: Tensor  # [E, B, obs]
    terminated: Tensor  # [E, B, 1], 1.0 where the episode really ended (no bootstrap)


FIELDS = ("obs", "act", "rew", "next_obs", "terminated")


class ReplayBuffers:
    """K ring buffers (`ring` k = run k of a pack) with capacities `capacities`."""

    def __init__(
        self, capacities: list[int], obs_dim: int, act_dim: int, device: torch.device
    ) -> None:
        self.device = device
        self.capacity = np.asarray(capacities, dtype=np.int64)  # [K]
        self.base = np.concatenate([[0], np.cumsum(self.capacity)[:-1]]).astype(np.int64)
        total = int(self.capacity.sum())
        self.obs = torch.zeros(total, obs_dim, device=device)
        self.act = torch.zeros(total, act_dim, device=device)
        self.rew = torch.zeros(total, 1, device=device)
        self.next_obs = torch.zeros(total, obs_dim, device=device)
        self.terminated = torch.zeros(total, 1, device=device)
        rings = len(capacities)
        self.pos = np.zeros(rings, dtype=np.int64)  # next slot to write, per ring
        self.size = np.zeros(rings, dtype=np.int64)
        self.added = np.zeros(rings, dtype=np.int64)  # transitions ever added, per ring

    def add(
        self,
        rings: np.ndarray,
        obs: np.ndarray,
        act: np.ndarray,
        rew: np.ndarray,
        next_obs: np.ndarray,
        terminated: np.ndarray,
    ) -> None:
        """Append L transitions; row i goes to ring `rings[i]` (rows grouped by ring, in order)."""
        counts = np.bincount(rings, minlength=len(self.capacity))
        rank = np.arange(len(rings)) - (np.cumsum(counts) - counts)[rings]  # place within ring
        slots = self.base[rings] + (self.pos[rings] + rank) % self.capacity[rings]
        idx = torch.from_numpy(slots).to(self.device)
        for store, values in ((self.obs, obs), (self.act, act), (self.next_obs, next_obs)):
            store[idx] = torch.as_tensor(values, dtype=torch.float32).to(self.device)
        self.rew[idx, 0] = torch.as_tensor(rew, dtype=torch.float32).to(self.device)
        self.terminated[idx, 0] = torch.as_tensor(terminated, dtype=torch.float32).to(self.device)
        self.pos = (self.pos + counts) % self.capacity
        self.size = np.minimum(self.size + counts, self.capacity)
        self.added += counts

    def indices(
        self, ring: int, members: int, batch_size: int, generator: torch.Generator
    ) -> Tensor:
        """Uniform mini-batch indices `[members, batch]` into ring `ring`, from its generator."""
        idx = torch.randint(
            0, int(self.size[ring]), (members, batch_size), generator=generator, device=self.device
        )
        return idx + int(self.base[ring])

    def gather(self, idx: Tensor) -> Batch:
        """The transitions at `idx` `[L, batch]`: one gather per field."""
        return Batch(*(getattr(self, name)[idx] for name in FIELDS))

    def sample(self, ring: int, members: int, batch_size: int, generator: torch.Generator) -> Batch:
        return self.gather(self.indices(ring, members, batch_size, generator))

    def states_since(self, ring: int, added_before: int) -> Tensor:
        """The states `s` of every transition ring `ring` got after it held `added_before`."""
        count = min(int(self.added[ring]) - added_before, int(self.capacity[ring]))
        order = (int(self.pos[ring]) - count + torch.arange(count)) % int(self.capacity[ring])
        return self.obs[(order + int(self.base[ring])).to(self.device)]  # [count, obs]

    def contents(self, ring: int) -> dict[str, Tensor]:
        """Ring `ring`'s stored transitions, oldest slot first (CPU copies)."""
        lo, size = int(self.base[ring]), int(self.size[ring])
        return {name: getattr(self, name)[lo : lo + size].cpu().clone() for name in FIELDS}

    def state_dict(self, ring: int) -> dict[str, Any]:
        return {
            **self.contents(ring),
            "pos": int(self.pos[ring]),
            "size": int(self.size[ring]),
            "added": int(self.added[ring]),
        }

    def load_state_dict(self, ring: int, state: dict[str, Any]) -> None:
        lo, size, pos = int(self.base[ring]), state["size"], state["pos"]
        if size > self.capacity[ring]:
            raise ValueError("a checkpoint's buffer is larger than this run's ring")
        # A full ring continued in a larger one (a run trained on to a larger budget):
        # its transitions go in oldest first, and the next one after them.
        rotate = size < self.capacity[ring] and pos != size
        for name in FIELDS:
            values = state[name]
            if rotate:
                values = torch.cat([values[pos:size], values[:pos]])
            getattr(self, name)[lo : lo + size] = values.to(self.device)
        self.pos[ring] = size if rotate else pos
        self.size[ring], self.added[ring] = size, state["added"]
