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


def adam_step(params: Tensor, grad: Tensor, m: Tensor, v: Tensor, step: Tensor, lr: float) -> None:
    """Adam (Kingma & Ba) in place on `[E, P]` rows, each row with its own step count.

    Element-wise, so agents stay independent (no norm across agents); the
    arithmetic is that of `torch.optim.Adam`.
    """
    beta1, beta2 = ADAM_BETAS
    m.lerp_(grad, 1 - beta1)
    v.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
    bias1 = 1 - beta1**step  # [E, 1]
    bias2_sqrt = (1 - beta2**step).sqrt()  # [E, 1]
    denom = (v.sqrt() / bias2_sqrt).add_(ADAM_EPS)
    params.addcdiv_(m * (lr / bias1), denom, value=-1.0)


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
        actor = self.actor_net.init(1, generator).to(device).expand(agents, -1)
        critic = self.critic_net.init(1, generator).to(device).expand(agents, -1)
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

    def broadcast(self, agent: int) -> None:
        """Copy agent `agent` (actor, critic, both targets, Adam state) to every agent."""
        for t in self.tensors().values():
            t.copy_(t[agent].clone().expand_as(t))

    def act(self, params: Tensor, obs: Tensor) -> Tensor:
        """Deterministic actions `[E, act]` of actor rows `params` `[E, P]` on obs `[E, obs]`."""
        with torch.no_grad():
            return self.actor_net(params, obs.unsqueeze(1)).squeeze(1)

    def update(self, batch: Batch, live: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """One DDPG step for the agents in `live` (all when None) on their own batches.

        batch holds one mini-batch per live agent `[L, B, ...]`. Returns the critic
        and actor losses `[L]` (detached, no host sync).
        """
        state = self.tensors()
        if live is not None:
            state = {name: t[live] for name, t in state.items()}  # gathered copies [L, ...]
        critic_loss, actor_loss = self._step(state, batch)
        if live is not None:
            for name, t in self.tensors().items():
                t[live] = state[name]
        return critic_loss, actor_loss

    def td_target(self, actor_target: Tensor, critic_target: Tensor, b: Batch) -> Tensor:
        """`y = r + gamma (1 - terminated) Q'(s', pi'(s'))` `[L, B, 1]`; truncation bootstraps."""
        with torch.no_grad():
            next_act = self.actor_net(actor_target, b.next_obs)  # [L, B, act]
            next_q = self.critic_net(
                critic_target, torch.cat([b.next_obs, next_act], -1)
            )  # [L, B, 1]
            return b.rew + self.hyper.gamma * (1.0 - b.terminated) * next_q

    def _step(self, s: dict[str, Tensor], b: Batch) -> tuple[Tensor, Tensor]:
        h = self.hyper
        y = self.td_target(s["actor_target"], s["critic_target"], b)  # [L, B, 1]
        actor = s["actor"].detach().requires_grad_(True)  # shares storage with s["actor"]
        critic = s["critic"].detach().requires_grad_(True)
        q = self.critic_net(critic, torch.cat([b.obs, b.act], -1))  # [L, B, 1]
        critic_loss = (q - y).pow(2).mean(dim=(1, 2))  # [L], eq. (4)
        pi = self.actor_net(actor, b.obs)  # [L, B, act]
        q_pi = self.critic_net(critic.detach(), torch.cat([b.obs, pi], -1))  # [L, B, 1]
        actor_loss = -q_pi.mean(dim=(1, 2))  # [L], eq. (2)
        (critic_loss.sum() + actor_loss.sum()).backward()

        with torch.no_grad():
            s["adam_step"] += 1
            assert actor.grad is not None and critic.grad is not None
            adam_step(actor, actor.grad, s["actor_m"], s["actor_v"], s["adam_step"], h.actor_lr)
            adam_step(
                critic, critic.grad, s["critic_m"], s["critic_v"], s["adam_step"], h.critic_lr
            )
            s["actor_target"].lerp_(s["actor"], h.tau)
            s["critic_target"].lerp_(s["critic"], h.tau)
        return critic_loss.detach(), actor_loss.detach()
