"""N DDPG agents trained as one batch (DESIGN.md section 2; the paper's eqs. (2)-(4)).

Every per-agent tensor has a leading agent dimension E (E = 1 for ddpg and
ddpg-param): the actor, the critic, their targets, and Adam's moments and step
counts. One `update` call trains any subset of the agents on their own
mini-batches; agents outside the subset keep their parameters, targets and
optimizer state exactly (the update gathers the live agents, so the cost
follows their number).

The update does critic and actor from one backward pass: the actor loss
`-Q(s, pi(s))` goes through a detached copy of the critic's parameters, so it
yields only the critic's action-gradient (eq. (2)), never critic weight
gradients; the actor therefore sees the critic from before this step's critic
update. The critic loss is eq. (4) with targets `y = r + gamma (1 - terminated)
Q'(s', pi'(s'))`: a time-limit truncation still bootstraps.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from mddpg_cli.buffer import Batch
from mddpg_cli.networks import StackedMLP

ADAM_BETAS = (0.9, 0.999)
ADAM_EPS = 1e-8

# The per-agent tensors that make up an agent; `select`/`broadcast` move all of them.
AGENT_TENSORS = (
    "actor",
    "actor_target",
    "critic",
    "critic_target",
    "actor_m",
    "actor_v",
    "critic_m",
    "critic_v",
    "adam_step",
)


@dataclass(frozen=True)
class Hyper:
    gamma: float
    tau: float
    actor_lr: float
    critic_lr: float


def adam(
    params: list[Tensor],
    grads: list[Tensor],
    m: list[Tensor],
    v: list[Tensor],
    steps: list[Tensor],
    lr: float,
) -> None:
    """Adam (Kingma & Ba) in place, one fused kernel over the listed tensors.

    Each listed tensor is one agent's row (or the whole `[E, P]` stack when every
    agent shares the step count); it is element-wise, so agents stay independent
    (no norm across agents), and its arithmetic is `torch.optim.Adam(fused=True)`'s.
    `steps` are the step counts after this step, one per listed tensor.
    """
    beta1, beta2 = ADAM_BETAS
    torch._fused_adam_(
        params,
        grads,
        m,
        v,
        [],
        steps,
        lr=lr,
        beta1=beta1,
        beta2=beta2,
        weight_decay=0.0,
        eps=ADAM_EPS,
        amsgrad=False,
        maximize=False,
    )


class Population:
    """The running agents: actor/critic stacks `[E, P]` with targets and Adam state."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        agents: int,
        *,
        hidden: int,
        critic_layer_norm: bool,
        final_init: float,
        hyper: Hyper,
        generator: torch.Generator,
        device: torch.device,
    ) -> None:
        self.agents = agents
        self.hyper = hyper
        self.actor_net = StackedMLP(
            [obs_dim, hidden, hidden, act_dim],
            layer_norm=True,
            tanh_output=True,
            final_init=final_init,
        )
        self.critic_net = StackedMLP(
            [obs_dim + act_dim, hidden, hidden, 1],
            layer_norm=critic_layer_norm,
            tanh_output=False,
            final_init=final_init,
        )
        # Algorithm 1 line 1: one distributor, copied to every running agent.
        actor = self.actor_net.repeat(self.actor_net.init(1, generator), agents).to(device)
        critic = self.critic_net.repeat(self.critic_net.init(1, generator), agents).to(device)
        self.actor = actor.clone()
        self.actor_target = actor.clone()
        self.critic = critic.clone()
        self.critic_target = critic.clone()
        self.actor_m = torch.zeros_like(self.actor)
        self.actor_v = torch.zeros_like(self.actor)
        self.critic_m = torch.zeros_like(self.critic)
        self.critic_v = torch.zeros_like(self.critic)
        self.adam_step = torch.zeros(agents, 1, device=device)

    def tensors(self) -> dict[str, Tensor]:
        return {name: getattr(self, name) for name in AGENT_TENSORS}

    def load(self, tensors: dict[str, Tensor]) -> None:
        for name in AGENT_TENSORS:
            getattr(self, name).copy_(tensors[name])

    def net_of(self, name: str) -> StackedMLP | None:
        """The network whose parameter buffer `name` is (None for the Adam step counts)."""
        if name == "adam_step":
            return None
        return self.actor_net if name.startswith("actor") else self.critic_net

    def agent(self, e: int) -> dict[str, Tensor]:
        """Copies of agent e's tensors as one-member buffers (adam_step: `[1, 1]`)."""
        out = {}
        for name, t in self.tensors().items():
            net = self.net_of(name)
            out[name] = t[e : e + 1].clone() if net is None else net.select(t, [e])
        return out

    def set_agent(self, e: int, tensors: dict[str, Tensor]) -> None:
        """Overwrite agent e with one-member buffers such as `agent` returns."""
        for name, t in self.tensors().items():
            net = self.net_of(name)
            if net is None:
                t[e : e + 1] = tensors[name]
            else:
                for view, value in zip(
                    net.member_views(t, [e]), net.member_views(tensors[name], [0]), strict=True
                ):
                    view.copy_(value)

    def broadcast(self, agent: int) -> None:
        """Copy agent `agent` (actor, critic, both targets, Adam state) to every agent."""
        for name, t in self.tensors().items():
            net = self.net_of(name)
            if net is None:
                t.copy_(t[agent].clone().expand_as(t))
            else:
                net.broadcast(t, agent)

    def act(self, params: Tensor, obs: Tensor) -> Tensor:
        """Deterministic actions `[E, act]` of the actor buffer `params` on obs `[E, obs]`."""
        with torch.no_grad():
            return self.actor_net(params, obs.unsqueeze(1)).squeeze(1)

    def update(self, batch: Batch, live: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """One DDPG step for the agents in `live` (all when None) on their own batches.

        batch holds one mini-batch per live agent `[L, B, ...]`. Returns the critic
        and actor losses `[L]` (detached, no host sync). Agents outside `live` keep
        every tensor bit for bit: the live agents' networks are gathered for the
        forward pass and their rows updated in place.
        """
        nets: tuple[Tensor, ...] = (self.actor, self.critic, self.actor_target, self.critic_target)
        if live is not None:
            nets = tuple(
                net.select(t, live)
                for net, t in zip((self.actor_net, self.critic_net) * 2, nets, strict=True)
            )  # L-member copies
        # Per-slot leaves: each layer's gradient lands in its own tensor.
        actor = [t.detach().requires_grad_(True) for t in self.actor_net.split(nets[0])]
        critic = [t.detach().requires_grad_(True) for t in self.critic_net.split(nets[1])]
        critic_loss, actor_loss = self._losses(actor, critic, nets[2], nets[3], batch)
        (critic_loss.sum() + actor_loss.sum()).backward()
        with torch.no_grad():
            self._apply(live, [_grad(t) for t in actor], [_grad(t) for t in critic])
        return critic_loss.detach(), actor_loss.detach()

    def td_target(self, actor_target: Tensor, critic_target: Tensor, b: Batch) -> Tensor:
        """`y = r + gamma (1 - terminated) Q'(s', pi'(s'))` `[L, B, 1]`; truncation bootstraps."""
        with torch.no_grad():
            next_act = self.actor_net(actor_target, b.next_obs)  # [L, B, act]
            next_q = self.critic_net(
                critic_target, torch.cat([b.next_obs, next_act], -1)
            )  # [L, B, 1]
            return b.rew + self.hyper.gamma * (1.0 - b.terminated) * next_q

    def _losses(
        self,
        actor: list[Tensor],
        critic: list[Tensor],
        actor_target: Tensor,
        critic_target: Tensor,
        b: Batch,
    ) -> tuple[Tensor, Tensor]:
        """Eq. (4) for the critic and eq. (2) for the actor, `[L]` each."""
        y = self.td_target(actor_target, critic_target, b)  # [L, B, 1]
        q = self.critic_net(critic, torch.cat([b.obs, b.act], -1))  # [L, B, 1]
        critic_loss = (q - y).pow(2).mean(dim=(1, 2))  # [L]
        pi = self.actor_net(actor, b.obs)  # [L, B, act]
        # Detached critic parameters: only the action-gradient dQ/da flows to the actor.
        q_pi = self.critic_net(
            [c.detach() for c in critic], torch.cat([b.obs, pi], -1)
        )  # [L, B, 1]
        return critic_loss, -q_pi.mean(dim=(1, 2))

    def _apply(
        self, live: Tensor | None, actor_grad: list[Tensor], critic_grad: list[Tensor]
    ) -> None:
        """Adam and the soft target update of the updated agents, in place.

        `*_grad` are per-slot gradients `[L, *shape]` of the updated agents.
        """
        h = self.hyper
        in_sync = live is None and bool((self.adam_step == self.adam_step[0]).all())
        rows = list(range(self.agents)) if live is None else live.tolist()
        self.adam_step[rows] += 1
        for net, params, grads, m, v, target, lr in (
            (
                self.actor_net,
                self.actor,
                actor_grad,
                self.actor_m,
                self.actor_v,
                self.actor_target,
                h.actor_lr,
            ),
            (
                self.critic_net,
                self.critic,
                critic_grad,
                self.critic_m,
                self.critic_v,
                self.critic_target,
                h.critic_lr,
            ),
        ):
            if in_sync:  # the common case: every agent, one step count, whole blocks
                steps = [self.adam_step[0, 0]] * len(net.slots)
                adam(net.split(params), grads, net.split(m), net.split(v), steps, lr)
                target.lerp_(params, h.tau)
                continue
            # One tensor per (agent, slot), each with its agent's own step count.
            steps = [self.adam_step[i, 0] for i in rows for _ in net.slots]
            agent_grads = [g[j] for j in range(len(rows)) for g in grads]
            adam(
                net.member_views(params, rows),
                agent_grads,
                net.member_views(m, rows),
                net.member_views(v, rows),
                steps,
                lr,
            )
            torch._foreach_lerp_(
                net.member_views(target, rows), net.member_views(params, rows), h.tau
            )


def _grad(t: Tensor) -> Tensor:
    assert t.grad is not None
    return t.grad
