"""The one replay buffer all agents share: preallocated ring arrays on the device.

It stores `(s, a, r, s', terminated)` with the action actually sent, in [-1, 1].
`sample` returns the mini-batches of all N agents from one index draw and one
gather per field: `[N, batch, ...]`.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor


class Batch(NamedTuple):
    obs: Tensor  # [E, B, obs]
    act: Tensor  # [E, B, act]
    rew: Tensor  # [E, B, 1]
    next_obs: Tensor  # [E, B, obs]
    terminated: Tensor  # [E, B, 1], 1.0 where the episode really ended (no bootstrap)


class ReplayBuffer:
    def __init__(self, capacity: int, obs_dim: int, act_dim: int, device: torch.device) -> None:
        self.capacity = capacity
        self.device = device
        self.obs = torch.zeros(capacity, obs_dim, device=device)
        self.act = torch.zeros(capacity, act_dim, device=device)
        self.rew = torch.zeros(capacity, 1, device=device)
        self.next_obs = torch.zeros(capacity, obs_dim, device=device)
        self.terminated = torch.zeros(capacity, 1, device=device)
        self.pos = 0  # next slot to write
        self.size = 0
        self.added = 0  # transitions ever added

    def __len__(self) -> int:
        return self.size

    def add(
        self,
        obs: np.ndarray,
        act: np.ndarray,
        rew: np.ndarray,
        next_obs: np.ndarray,
        terminated: np.ndarray,
    ) -> None:
        """Append L transitions (arrays with a leading dimension L)."""
        n = len(rew)
        idx = (self.pos + torch.arange(n)) % self.capacity
        if self.device.type != "cpu":
            idx = idx.to(self.device)
        for store, values in ((self.obs, obs), (self.act, act), (self.next_obs, next_obs)):
            store[idx] = torch.as_tensor(values, dtype=torch.float32, device=self.device)
        self.rew[idx, 0] = torch.as_tensor(rew, dtype=torch.float32, device=self.device)
        self.terminated[idx, 0] = torch.as_tensor(
            terminated, dtype=torch.float32, device=self.device
        )
        self.pos = (self.pos + n) % self.capacity
        self.size = min(self.size + n, self.capacity)
        self.added += n

    def sample(self, members: int, batch_size: int, generator: torch.Generator) -> Batch:
        """Independent uniform mini-batches for `members` agents: `[members, batch, ...]`."""
        idx = torch.randint(
            0, self.size, (members, batch_size), generator=generator, device=self.device
        )
        return Batch(
            self.obs[idx], self.act[idx], self.rew[idx], self.next_obs[idx], self.terminated[idx]
        )

    def states_since(self, added_before: int) -> Tensor:
        """The states `s` of every transition added after `added` was `added_before`."""
        count = min(self.added - added_before, self.capacity)
        idx = (self.pos - count + torch.arange(count)) % self.capacity
        return self.obs[idx.to(self.device)]  # [count, obs]
