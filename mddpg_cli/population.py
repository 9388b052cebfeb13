"""N DDPG agents trained as one batch (the paper's eqs. (2)-(4)).

Every per-agent tensor has a leading agent dimension E (E = 1 for ddpg and
ddpg-param): the actor, the critic, their targets, and Adam's moments and step
counts. One `update` call trains any subset of the agents on their own
mini-batches; agents outside the subset keep their parameters, targets and
optimizer state exactly. By default every agent is computed and only the live ones
step (cheapest where per-operation overhead dominates); a gathered update gathers
the live agents' networks first, so its cost follows their number.

The update backpropagates by hand (`StackedMLP.backward`), so it computes only
the gradients DDPG needs. The critic sees `(s, a)` for its loss, eq. (4), and
`(s, pi(s))` for the actor loss, eq. (2), as one batch of 2B rows; its weights
learn from the first B rows alone, and the actor gets only the critic's
action-gradient dQ/da from the others, so it sees the critic from before this
step's critic update. Targets are `y = r + gamma (1 - terminated) Q'(s', pi'(s'))`:
a time-limit truncation still bootstraps. The tests hold all of this against a
textbook `nn.Linear` agent trained by autograd and `torch.optim.Adam`.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from mddpg_cli import networks
from mddpg_cli.buffer import Batch
from mddpg_cli.errors import MddpgError
from mddpg_cli.networks import StackedMLP, Tape, threads_constant

F32, BF16 = torch.float32, torch.bfloat16
# The `precision` setting: the (actor, critic) precision of the hidden layers' products.
PRECISIONS = {
    "fp32": (F32, F32),
    "bf16": (BF16, BF16),
    "bf16-actor": (BF16, F32),
    "bf16-critic": (F32, BF16),
}
# Per-layer views of actor, critic, actor target and critic target (and, in
# `LayerViews`, of the actor's and critic's gradient buffers after them).
Views = list[Tensor]
NetViews = tuple[Views, Views, Views, Views]
LayerViews = tuple[Views, Views, Views, Views, Views, Views]
ADAM_BETAS = (0.9, 0.999)
ADAM_EPS = 1e-8
ACT_ROWS = 8  # see `Population.act`
# A compiled update of more agents than this runs them in blocks of at most this many,
# each block one call of the compiled graph: a block's activations stay nearer the CPU
# from its forward pass to its backward pass (measured: 3-5% on a 48-run pack, 14% on
# the update alone), and a big pack compiles one block size only (and its gathered
# variant).
BLOCK = 16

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


# The buffers Adam and the target update step one agent at a time (`_member_views`).
STEPPED_ALONE = (
    "actor", "actor_target", "actor_m", "actor_v", "actor_grad32",
    "critic", "critic_target", "critic_m", "critic_v", "critic_grad32",
)  # fmt: skip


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
        generator: torch.Generator | None,
        device: torch.device,
        precision: tuple[torch.dtype, torch.dtype] = (F32, F32),
        compiled: bool = False,
        block: int = BLOCK,
    ) -> None:
        self.agents = agents
        self.compiled = compiled
        # Agents per call of the compiled graph: as few blocks of at most `block` as
        # cover the population, all of one size (a compiled agent's bits are the same
        # in any population of two or more, so blocks change no bits).
        blocks = -(-agents // block) if compiled else 1
        self.block = -(-agents // blocks)
        self.hyper = hyper
        # Of the hidden layers' matrix products in `update`: actor's, critic's.
        self.precision = precision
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
        self.actor = torch.zeros(agents * self.actor_net.size, device=device)
        self.actor_target = torch.zeros_like(self.actor)
        self.critic = torch.zeros(agents * self.critic_net.size, device=device)
        self.critic_target = torch.zeros_like(self.critic)
        self.actor_m = torch.zeros_like(self.actor)
        self.actor_v = torch.zeros_like(self.actor)
        self.critic_m = torch.zeros_like(self.critic)
        self.critic_v = torch.zeros_like(self.critic)
        self.adam_step = torch.zeros(agents, 1, device=device)
        # Gradient buffers, and the per-layer views the update of all agents uses,
        # made once: the buffers are only ever changed in place.
        self.actor_grad = torch.zeros_like(self.actor, dtype=precision[0])
        self.critic_grad = torch.zeros_like(self.critic, dtype=precision[1])
        # Adam steps in fp32: bf16 gradients are copied here first.
        self.actor_grad32 = self.actor_grad if precision[0] == F32 else self.actor.clone()
        self.critic_grad32 = self.critic_grad if precision[1] == F32 else self.critic.clone()
        # Adam and the target update step each agent's slots as tensors of their own,
        # so an agent's arithmetic never depends on where it sits in the population
        # (a kernel treats the ends of a long buffer differently from its middle): an
        # agent steps bit for bit alike alone, in any pack, and when resumed elsewhere.
        self._member_views = {
            name: [self._net(name).member_views(getattr(self, name), [e]) for e in range(agents)]
            for name in STEPPED_ALONE
        }
        self._step_views = [self.adam_step[e, 0] for e in range(agents)]
        self._all_agents = self._layer_views(
            (self.actor, self.critic, self.actor_target, self.critic_target),
            (self.actor_grad, self.critic_grad),
        )
        if generator is not None:
            self.init_members(range(agents), generator)

    def init_members(self, members: range, generator: torch.Generator) -> None:
        """Algorithm 1 line 1: one fresh distributor (actor, critic, targets equal to
        them, no Adam history) drawn from `generator`, copied to each of `members`."""
        actor, critic = self.actor_net.init(1, generator), self.critic_net.init(1, generator)
        fresh = {"actor": actor, "actor_target": actor, "critic": critic, "critic_target": critic}
        for name, t in self.tensors().items():
            net = self.net_of(name)
            if net is None:  # the Adam step counts
                t[members.start : members.stop] = 0
                continue
            one = fresh.get(name, torch.zeros(net.size))  # Adam moments start at zero
            net.assign(t, members.start, net.repeat(one, len(members)))

    def tensors(self) -> dict[str, Tensor]:
        return {name: getattr(self, name) for name in AGENT_TENSORS}

    def _net(self, name: str) -> StackedMLP:
        net = self.net_of(name)
        assert net is not None, name
        return net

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

    def broadcast(self, agent: int, targets: range | None = None) -> None:
        """Copy agent `agent` (actor, critic, both targets, Adam state) to the agents
        `targets` (default: every agent)."""
        span = slice(None) if targets is None else slice(targets.start, targets.stop)
        for name, t in self.tensors().items():
            net = self.net_of(name)
            if net is None:
                t[span] = t[agent].clone()
            else:
                net.broadcast(t, agent, targets)

    def act(self, params: Tensor, obs: Tensor) -> Tensor:
        """Deterministic actions `[E, act]` of the actor buffer `params` on obs `[E, obs]`.

        The one observation per member goes in as a block of ACT_ROWS rows: products of
        a single row are computed by kernels that the GEMM library picks by the number
        of members, so an agent's actions would depend on the size of its pack.
        """
        rows = obs.unsqueeze(1).expand(-1, ACT_ROWS, -1)  # [E, ACT_ROWS, obs]
        with torch.no_grad():
            return self.actor_net(params, rows)[:, 0]

    def update(
        self,
        batch: Batch,
        live: Tensor | None = None,
        *,
        gathered: bool = False,
        passengers: int = 0,
    ) -> tuple[Tensor, Tensor]:
        """One DDPG step for the agents in `live` (all when None) on their own batches.

        Two modes. By default `batch` holds one mini-batch per agent of the population
        `[E, B, ...]`: every agent is computed and only the live ones step (cheapest
        where per-operation overhead dominates: small networks, most agents live). With
        `gathered`, it holds one per live agent `[L, B, ...]` and the live agents'
        networks are gathered first, so the cost follows their number; its last
        `passengers` agents are computed and do not step (they fill a compiled update up
        to a size it has compiled). Returns the stepped agents' critic and actor losses
        `[L]` (detached, no host sync). Agents outside them keep every tensor bit for bit.
        """
        if gathered and live is None:
            raise ValueError("a gathered update needs the live agents")
        rows_expected = self.agents if live is None or not gathered else live.numel()
        if batch.obs.shape[0] != rows_expected:
            raise ValueError(
                f"the batch has {batch.obs.shape[0]} mini-batches; this update needs "
                f"{rows_expected}"
            )
        if gathered:  # the live agents' networks gathered first, so the cost follows them
            assert live is not None
            critic_loss, actor_loss = self._gathered_blocks(live, batch, live.numel() - passengers)
        else:
            critic_loss, actor_loss = self._every_agents_gradients(batch)
        if passengers:
            assert live is not None and gathered
            live = live[:-passengers]
            critic_loss, actor_loss = critic_loss[:-passengers], actor_loss[:-passengers]
        rows = list(range(self.agents)) if live is None else live.tolist()
        if not gathered:
            if self.precision[0] != F32:
                self.actor_grad32.copy_(self.actor_grad)
            if self.precision[1] != F32:
                self.critic_grad32.copy_(self.critic_grad)
            if live is not None:
                critic_loss, actor_loss = critic_loss[live], actor_loss[live]
        self._apply(rows)
        return critic_loss, actor_loss

    def _every_agents_gradients(self, batch: Batch) -> tuple[Tensor, Tensor]:
        """`_gradients` of every agent into the population's gradient buffers, a block
        of agents at a time; the last block ends at the last agent, so it may compute
        some agents of the block before it again (the same bits, written twice)."""
        gradients = compiled_gradients() if self.compiled else Population._gradients
        if self.block == self.agents:
            return gradients(
                self, *self._lowered(*self._all_agents[:4]), *self._all_agents[4:], batch
            )
        critic_loss = torch.empty(self.agents, device=self.actor.device)
        actor_loss = torch.empty_like(critic_loss)
        for first in [*range(0, self.agents - self.block, self.block), self.agents - self.block]:
            span = slice(first, first + self.block)
            a, c, a_target, c_target, a_grad, c_grad = (
                [v[span] for v in views] for views in self._all_agents
            )
            critic_loss[span], actor_loss[span] = gradients(
                self, *self._lowered(a, c, a_target, c_target), a_grad, c_grad,
                Batch(*(t[span] for t in batch)),
            )  # fmt: skip
        return critic_loss, actor_loss

    def _gathered_blocks(self, live: Tensor, batch: Batch, stepping: int) -> tuple[Tensor, Tensor]:
        """`_gathered_gradients` of the agents `live` (`batch` holds their mini-batches), a
        block at a time, and the gradients of the first `stepping` of them into their rows
        of the step buffers; returns the losses of all of `live`."""
        gradients = compiled_gathered() if self.compiled else Population._gathered_gradients
        size = self.block if self.block < self.agents else live.numel()
        if live.numel() % size:
            raise ValueError(f"a gathered update of {self.agents} agents gathers blocks of {size}")
        losses = []
        for first in range(0, live.numel(), size):
            span = slice(first, first + size)
            critic_loss, actor_loss, *grads = gradients(
                self, *self._all_agents[:4], live[span], Batch(*(t[span] for t in batch))
            )
            losses.append((critic_loss, actor_loss))
            steps = max(0, min(size, stepping - first))  # passengers do not step
            for net, full, part in (
                (self.actor_net, self.actor_grad32, grads[0]),
                (self.critic_net, self.critic_grad32, grads[1]),
            ):
                for s, v in zip(net.slots, part, strict=True):
                    s.view(full, self.agents).index_copy_(0, live[span][:steps], v[:steps].float())
        return torch.cat([c for c, _ in losses]), torch.cat([a for _, a in losses])

    def _gathered_gradients(
        self,
        actor: list[Tensor],
        critic: list[Tensor],
        actor_target: list[Tensor],
        critic_target: list[Tensor],
        live: Tensor,
        b: Batch,
    ) -> tuple[Tensor, Tensor, list[Tensor], list[Tensor]]:
        """`_gradients` of the agents `live` (`b` holds their batches), from the whole
        population's per-layer views; returns their losses and their per-layer actor
        and critic gradients `[L, ...]`."""
        nets = [
            [v.index_select(0, live) for v in views]
            for views in (actor, critic, actor_target, critic_target)
        ]
        dtypes = self.precision
        actor_grad = [torch.empty_like(v, dtype=dtypes[0]) for v in nets[0]]
        critic_grad = [torch.empty_like(v, dtype=dtypes[1]) for v in nets[1]]
        critic_loss, actor_loss = self._gradients(*self._lowered(*nets), actor_grad, critic_grad, b)
        return critic_loss, actor_loss, actor_grad, critic_grad

    def _lowered(self, actor: Views, critic: Views, actor_t: Views, critic_t: Views) -> NetViews:
        """The per-layer views of actor, critic and their targets, each network's hidden
        layers in its precision (its output layer stays fp32)."""
        a, c = self.precision
        an, cn = self.actor_net, self.critic_net
        return (
            an.lowered(actor, a), cn.lowered(critic, c),
            an.lowered(actor_t, a), cn.lowered(critic_t, c),
        )  # fmt: skip

    def _gradients(
        self,
        actor: list[Tensor],
        critic: list[Tensor],
        actor_target: list[Tensor],
        critic_target: list[Tensor],
        actor_grad: list[Tensor],
        critic_grad: list[Tensor],
        b: Batch,
    ) -> tuple[Tensor, Tensor]:
        """Eqs. (2) and (4) and their gradients, written into `actor_grad` and
        `critic_grad` (per-layer views); returns each agent's critic and actor loss."""
        n = b.obs.shape[1]
        y = self.td_target(actor_target, critic_target, b)  # [L, B, 1]
        pi_tape, q_tape = Tape(), Tape()
        pi = self.actor_net(actor, b.obs, pi_tape)  # [L, B, act]
        # Q(s, a) for the critic loss and Q(s, pi(s)) for the actor loss in one pass.
        q_both = self.critic_net(
            critic,
            torch.cat([torch.cat([b.obs, b.act], -1), torch.cat([b.obs, pi], -1)], 1),
            q_tape,
        )  # [L, 2B, 1]
        q, q_pi = q_both[:, :n], q_both[:, n:]
        critic_loss = (q - y).pow(2).mean(dim=(1, 2))  # eq. (4)
        actor_loss = -q_pi.mean(dim=(1, 2))  # eq. (2)
        # dL/dQ of both losses; the critic's weights learn from eq. (4) alone, and the
        # actor gets only the action-gradient dQ/da of eq. (2).
        dq = torch.cat([(2.0 / n) * (q - y), torch.full_like(q_pi, -1.0 / n)], 1)
        act_cols = slice(b.obs.shape[-1], None)
        d_pi = self.critic_net.backward(
            critic,
            q_tape,
            dq,
            critic_grad,
            weight_rows=slice(0, n),
            input_grad=(slice(n, None), act_cols),
        )
        assert d_pi is not None
        self.actor_net.backward(actor, pi_tape, d_pi, actor_grad)
        return critic_loss, actor_loss

    def gathered_sizes(self) -> list[int]:
        """The numbers of live agents a compiled update of this population gathers: whole
        blocks where it runs in blocks, else the powers of two (at least 2) below it."""
        if self.block < self.agents:
            return [self.block]
        return [n for n in (2**k for k in range(1, self.agents.bit_length())) if n < self.agents]

    def warm_up(self, batch_size: int, gathered: bool = False) -> float:
        """Compile the update for this population's shapes now (its first update would),
        and with `gathered` every gathered update it can meet, on batches of zeros that
        only touch the gradient buffers; returns the seconds."""
        import time

        started = time.perf_counter()
        e, obs, act = self.agents, self.actor_net.sizes[0], self.actor_net.sizes[-1]

        def zeros(members: int, width: int) -> Tensor:
            return torch.zeros(members, batch_size, width, device=self.actor.device)

        def batch(members: int) -> Batch:
            return Batch(*(zeros(members, n) for n in (obs, act, 1, obs, 1)))

        try:
            self._every_agents_gradients(batch(e))
            for size in self.gathered_sizes() if gathered else []:
                live = torch.arange(size, device=self.actor.device)
                self._gathered_blocks(live, batch(size), stepping=size)
        except Exception as exc:  # no C++ compiler, an unwritable cache, ...
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:200]
            raise MddpgError(
                f"could not compile the update ({type(exc).__name__}: {first}); train "
                "with --compile off (or --set compile=off), the eager update"
            ) from None
        return time.perf_counter() - started

    def _layer_views(self, nets: Sequence[Tensor], grads: Sequence[Tensor]) -> LayerViews:
        """Per-layer views of actor, critic, their targets, and the two gradient buffers."""
        actor, critic, actor_target, critic_target = nets
        return (
            self.actor_net.split(actor),
            self.critic_net.split(critic),
            self.actor_net.split(actor_target),
            self.critic_net.split(critic_target),
            self.actor_net.split(grads[0]),
            self.critic_net.split(grads[1]),
        )

    def td_target(
        self, actor_target: Tensor | list[Tensor], critic_target: Tensor | list[Tensor], b: Batch
    ) -> Tensor:
        """`y = r + gamma (1 - terminated) Q'(s', pi'(s'))` `[L, B, 1]`; truncation bootstraps."""
        next_act = self.actor_net(actor_target, b.next_obs)  # [L, B, act]
        next_q = self.critic_net(critic_target, torch.cat([b.next_obs, next_act], -1))
        return b.rew + self.hyper.gamma * (1.0 - b.terminated) * next_q

    def _apply(self, rows: list[int]) -> None:
        """Adam and the soft target update of the agents `rows`, in place, from the fp32
        gradient buffers; each agent with its own step count."""
        h = self.hyper
        self.adam_step[rows] += 1
        views = self._member_views
        for net, lr in (("actor", h.actor_lr), ("critic", h.critic_lr)):

            def listed(name: str) -> list[Tensor]:
                return [v for e in rows for v in views[name][e]]

            params = listed(net)
            steps = [self._step_views[e] for e in rows for _ in views[net][e]]
            adam(params, listed(net + "_grad32"), listed(net + "_m"), listed(net + "_v"), steps, lr)
            torch._foreach_lerp_(listed(net + "_target"), params, h.tau)


def _compile(function: Callable[..., Any]) -> Callable[..., Any]:
    """`function` compiled by torch.compile for static shapes: each population size
    compiles once per process, and inductor's on-disk cache (under
    ~/.cache/mddpg/inductor unless TORCHINDUCTOR_CACHE_DIR says otherwise) makes the next
    process's compile short."""
    os.environ.setdefault(
        "TORCHINDUCTOR_CACHE_DIR", str(Path.home() / ".cache" / "mddpg" / "inductor")
    )
    threads_constant()
    # Each population size (and thread count) is a compile of its own; past the limit
    # torch would run the eager code instead, silently: a process that plans a grid
    # measures many sizes.
    torch._dynamo.config.recompile_limit = 256
    # Where bf16 products are computed in fp32 (`networks.emulated`), inductor would drop
    # the round trip to bf16 of each product's operands (it keeps fp32 between the ops it
    # fuses); told to round where the code does, the compiled update stays bf16 arithmetic.
    rounding = not networks.CPU_BF16_KERNELS
    return torch.compile(function, dynamic=False, options={"emulate_precision_casts": rounding})


@functools.cache
def compiled_gradients() -> Callable[..., tuple[Tensor, Tensor]]:
    """`Population._gradients` compiled (inductor fuses the element-wise chains of
    LayerNorm, ReLU and the losses into the loops around the products). The compiled
    kernels do not depend on where an agent sits in the population: its bits are the
    same in any population of two or more agents."""
    return _compile(Population._gradients)


@functools.cache
def compiled_gathered() -> Callable[..., tuple[Tensor, Tensor, list[Tensor], list[Tensor]]]:
    """`Population._gathered_gradients` compiled like `compiled_gradients`: the gather of
    the live agents' layers is part of the compiled graph."""
    return _compile(Population._gathered_gradients)
