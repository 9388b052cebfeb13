"""Exploration noise: Ornstein-Uhlenbeck action noise and adaptive parameter noise.

Parameter noise follows the paper's section III and Plappert et al. (2017):
`theta~ = theta + N(0, sigma^2 I)` on the actor's linear weights and biases (not
on LayerNorm), the distance `d(pi, pi~)` of the paper measured in the normalised
action space, and eq. (5) for sigma, with a clamp the paper lacks (a saturated
tanh reads d = 0 and would let sigma grow without bound).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from mddpg_cli.networks import StackedMLP


class OUNoise:
    """One Ornstein-Uhlenbeck process per agent: `[N, act_dim]`, reset each episode.

    It lives on the host beside the envs, with its own numpy generator: the actions
    go to the envs there anyway, and a run's noise stays its own inside a pack.
    """

    def __init__(
        self,
        agents: int,
        act_dim: int,
        *,
        theta: float,
        sigma: float,
        dt: float,
        rng: np.random.Generator,
    ) -> None:
        self.theta = theta
        self.scale = sigma * math.sqrt(dt)
        self.dt = dt
        self.rng = rng
        self.state = np.zeros((agents, act_dim), dtype=np.float32)

    def reset(self) -> None:
        self.state[:] = 0.0

    def sample(self) -> np.ndarray:
        """Advance every agent's process one step and return it `[N, act_dim]`."""
        shock = self.rng.standard_normal(self.state.shape, dtype=np.float32)
        self.state += -self.theta * self.state * self.dt + self.scale * shock
        return self.state


def perturb(
    net: StackedMLP,
    params: Tensor,
    sigma: float,
    generator: torch.Generator,
    *,
    shared: bool = False,
) -> Tensor:
    """`theta + eps` with `eps ~ N(0, sigma^2 I)` on each member's linear weights and biases.

    Each member draws its own eps unless `shared`, where one draw is used by every
    member (the literal "perturb the distributor, then copy"). LayerNorm is untouched.
    """
    members = net.members(params)
    if shared:
        one = torch.randn(net.size, generator=generator, device=params.device)
        eps = net.repeat(one, members)
    else:
        eps = torch.randn(params.shape, generator=generator, device=params.device)
    return params + sigma * eps * net.noise_mask(members, params.device)


def distance(actor: StackedMLP, theta: Tensor, theta_tilde: Tensor, states: Tensor) -> float:
    """`sqrt(mean over states and action dims of (pi_theta(s) - pi_theta~(s))^2)`.

    theta, theta_tilde: one-member buffers; states `[G, obs_dim]`.
    """
    with torch.no_grad():
        x = states.unsqueeze(0)  # [1, G, obs]
        diff = actor(theta, x) - actor(theta_tilde, x)  # [1, G, act]
        return float(diff.pow(2).mean().sqrt())


def adapt_sigma(
    sigma: float, d: float, *, delta: float, alpha: float, sigma_min: float, sigma_max: float
) -> float:
    """Eq. (5): grow sigma by alpha when d < delta, else shrink it; then clamp."""
    sigma = sigma * alpha if d < delta else sigma / alpha
    return min(max(sigma, sigma_min), sigma_max)
