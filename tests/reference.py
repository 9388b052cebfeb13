"""A textbook DDPG agent built from `nn.Linear` layers and `torch.optim.Adam`.

The tests hold the batched population against it: the stack with E = 1 must
compute exactly what this plain implementation computes.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from mddpg_cli.buffer import Batch
from mddpg_cli.networks import StackedMLP


def mlp_from_stack(stack: StackedMLP, params: Tensor) -> nn.Sequential:
    """An `nn.Sequential` with the weights of one member's buffer `params` `[P]`."""
    layers: list[nn.Module] = []
    last = len(stack.layers) - 1
    for i, layer in enumerate(stack.layers):
        n_in, n_out = layer.weight.shape
        linear = nn.Linear(n_in, n_out)
        with torch.no_grad():
            linear.weight.copy_(layer.weight.view(params, 1)[0].T)
            linear.bias.copy_(layer.bias.view(params, 1)[0, 0])
        layers.append(linear)
        if i == last:
            break
        if layer.norm_gain is not None and layer.norm_bias is not None:
            norm = nn.LayerNorm(n_out)
            with torch.no_grad():
                norm.weight.copy_(layer.norm_gain.view(params, 1)[0, 0])
                norm.bias.copy_(layer.norm_bias.view(params, 1)[0, 0])
            layers.append(norm)
        layers.append(nn.ReLU())
    if stack.tanh_output:
        layers.append(nn.Tanh())
    return nn.Sequential(*layers)


def flat_from_mlp(stack: StackedMLP, module: nn.Sequential) -> Tensor:
    """The one-member buffer `[P]` of `stack` that holds `module`'s weights."""
    params = torch.zeros(stack.size)
    linears = [m for m in module if isinstance(m, nn.Linear)]
    norms = [m for m in module if isinstance(m, nn.LayerNorm)]
    for layer, linear in zip(stack.layers, linears, strict=True):
        layer.weight.view(params, 1)[0].copy_(linear.weight.detach().T)
        layer.bias.view(params, 1)[0, 0].copy_(linear.bias.detach())
    with_norm = [layer for layer in stack.layers if layer.norm_gain is not None]
    for layer, norm in zip(with_norm, norms, strict=True):
        assert layer.norm_gain is not None and layer.norm_bias is not None
        layer.norm_gain.view(params, 1)[0, 0].copy_(norm.weight.detach())
        layer.norm_bias.view(params, 1)[0, 0].copy_(norm.bias.detach())
    return params


class ReferenceDDPG:
    def __init__(
        self,
        actor: nn.Sequential,
        critic: nn.Sequential,
        *,
        gamma: float,
        tau: float,
        actor_lr: float,
        critic_lr: float,
    ) -> None:
        import copy

        self.actor, self.critic = actor, critic
        self.actor_target, self.critic_target = copy.deepcopy(actor), copy.deepcopy(critic)
        self.actor_opt = torch.optim.Adam(actor.parameters(), lr=actor_lr)
        self.critic_opt = torch.optim.Adam(critic.parameters(), lr=critic_lr)
        self.gamma, self.tau = gamma, tau

    def update(self, b: Batch) -> None:
        """One step on a batch `[B, ...]`: critic eq. (4) and actor eq. (2), one backward."""
        with torch.no_grad():
            next_q = self.critic_target(torch.cat([b.next_obs, self.actor_target(b.next_obs)], -1))
            y = b.rew + self.gamma * (1 - b.terminated) * next_q
        critic_loss = (self.critic(torch.cat([b.obs, b.act], -1)) - y).pow(2).mean()
        for p in self.critic.parameters():
            p.requires_grad_(False)
        actor_loss = -self.critic(torch.cat([b.obs, self.actor(b.obs)], -1)).mean()
        for p in self.critic.parameters():
            p.requires_grad_(True)
        self.actor_opt.zero_grad()
        self.critic_opt.zero_grad()
        (critic_loss + actor_loss).backward()
        self.actor_opt.step()
        self.critic_opt.step()
        with torch.no_grad():
            for net, target in ((self.actor, self.actor_target), (self.critic, self.critic_target)):
                for p, t in zip(net.parameters(), target.parameters(), strict=True):
                    t.lerp_(p, self.tau)
