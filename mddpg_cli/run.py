"""One run of a pack: its own state, and Algorithm 1's episode start (lines 1-5) and end
(line 13), its evaluations and its policy snapshots.

Everything a run owns stays its own: env copies, replay ring, OU noise, sigma, random
generators, eval seeds, counters, budget, distributor and sink. The pack's shared parts
(the population, the replay buffers, the acting weights, the eval envs) are reached
through `pack`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol

import numpy as np
import torch
from torch import Tensor

from mddpg_cli.buffer import ReplayBuffers
from mddpg_cli.config import TrainConfig
from mddpg_cli.envs import EnvInfo, make_env
from mddpg_cli.errors import DivergedError, MddpgError
from mddpg_cli.noise import OUNoise, adapt_sigma, distance, perturb
from mddpg_cli.population import Population
from mddpg_cli.records import (
    POLICY_FORMAT,
    EpisodeRecord,
    EvalEpisodes,
    EvalRecord,
    MetricsSink,
    PolicySnapshot,
    Progress,
    TrainResult,
)


class _Fixes(Protocol):
    def fix(self, members: range, weights: Tensor) -> None: ...


class _Laps(Protocol):
    totals: dict[str, float]


class PackParts(Protocol):
    """What a run uses of the pack that trains it (`trainer.Pack`): a protocol, so that
    this module needs nothing of the trainer, which builds the runs."""

    device: torch.device
    population: Population
    buffers: ReplayBuffers
    acting: _Fixes  # the actors the members act with
    clock: _Laps  # where the pack's time goes
    started: float  # the session's clock
    stop_requested: bool
    compile_s: float

    def evaluate(self, actor: Tensor, seed: int, episodes: int) -> EvalEpisodes: ...


@dataclass
class Counters:
    """What a run's future depends on besides its networks, replay ring and random
    generators, saved and restored whole by its checkpoint: a new counter is one field."""

    sigma: float  # the parameter-noise std, adapted after each episode
    next_adapt: int  # env step of the next sigma adaptation (adapt_every mode)
    next_eval: int  # env step of the next evaluation
    next_checkpoint: int  # env step of the next periodic checkpoint
    env_steps: int = 0  # every agent's steps together
    agent_steps: int = 0  # the pack loop's steps of this run (its slowest agent's)
    episodes: int = 0
    evals: int = 0
    best_eval: float | None = None
    eval_history: list[float] = field(default_factory=list)
    last_return: float | None = None  # the selected agent's, last episode
    last_distance: float | None = None  # the last measured d
    envs_seeded: bool = False  # the training envs got their first reset seeds


CHECKPOINT_FORMAT = "mddpg-checkpoint-v2"  # what `Run.capture` writes and `restore` reads


def _seeds(seed: int, count: int) -> list[int]:
    """Independent child seeds of the run seed, one per random stream."""
    return [int(s.generate_state(1)[0]) for s in np.random.SeedSequence(seed).spawn(count)]


def eval_seed_of(seed: int) -> int:
    """The first reset seed of a run's evaluations (the k-th episode resets with it + k)."""
    return _seeds(seed, 6)[4]


class Run:
    """One run of a pack. Its agents are the population's members `members`; its buffer
    is ring `ring`."""

    def __init__(self, config: TrainConfig, ring: int, first: int, pack: PackParts) -> None:
        c = config
        self.config = c
        self.ring = ring
        self.members = range(first, first + c.agents)
        self.pack = pack
        init_seed, torch_seed, numpy_seed, self.env_seed, self.eval_seed, ou_seed = _seeds(
            c.seed, 6
        )
        self.envs = []
        for _ in self.members:
            env, self.info = make_env(c.env, max_episode_steps=c.max_episode_steps)
            self.envs.append(env)
        self.generator = torch.Generator(device=pack.device).manual_seed(torch_seed)
        self.np_random = np.random.default_rng(numpy_seed)
        pack.population.init_members(self.members, torch.Generator().manual_seed(init_seed))
        self.ou = OUNoise(
            c.agents,
            self.info.act_dim,
            theta=c.ou_theta,
            sigma=c.ou_sigma,
            dt=c.ou_dt,
            rng=np.random.default_rng(ou_seed),
        )
        # Everything a checkpoint saves besides networks, buffer and generators.
        self.counters = Counters(
            sigma=c.sigma0,
            next_adapt=c.adapt_every,
            next_eval=c.eval_every if c.eval_every else c.steps + 1,
            next_checkpoint=c.checkpoint_every or c.steps + 1,
        )
        # Parameter noise: the sigma and the distributor and perturbed actors this episode
        # started from.
        self.episode_sigma = c.sigma0
        self.start_actor: Tensor | None = None
        self.perturbed_start: Tensor | None = None
        # This episode's updates, and its returns and lengths per agent.
        self.updates = 0  # agent updates this episode
        self.returns = np.zeros(c.agents)
        self.lengths = np.zeros(c.agents, dtype=np.int64)
        self.running = np.zeros(c.agents, dtype=bool)  # agents still in this episode
        self.added_before = 0  # the ring's transitions before this episode
        self.best_snapshot: PolicySnapshot | None = None
        self.status = "running"  # then finished, interrupted or diverged (the database's words)
        self.message: str | None = None
        self.wall_before = 0.0  # wall time of earlier sessions of a resumed run
        self.sink: MetricsSink | None = None
        self.progress: Callable[[Progress], None] | None = None

    @property
    def training(self) -> bool:
        return self.status == "running"

    @property
    def env_steps(self) -> int:
        return self.counters.env_steps

    @property
    def agent_steps(self) -> int:
        return self.counters.agent_steps

    @property
    def episodes(self) -> int:
        return self.counters.episodes

    def begin(self, sink: MetricsSink, progress: Callable[[Progress], None] | None) -> bool:
        """Take the sink and progress callback the pack gives; False for a run already at
        its budget (a finished run continued to none), which is finished."""
        self.sink, self.progress = sink, progress
        if self.counters.env_steps >= self.config.steps:
            self.status = "finished"
        return self.training

    # ------------------------------------------------------------ Algorithm 1
    def start_episode(self) -> np.ndarray:
        """Lines 1-5: theta of the distributor, each agent's theta + eps_i, env resets.
        Returns the agents' first observations `[N, obs]`."""
        c, pop, n = self.config, self.pack.population, self.config.agents
        self.start_actor = self.distributor().clone()  # one-member buffer
        self.episode_sigma = self.counters.sigma
        self.perturbed_start = None
        if c.param_noise:
            self.perturbed_start = perturb(
                pop.actor_net,
                pop.actor_net.repeat(self.start_actor, n),
                self.counters.sigma,
                self.generator,
                shared=c.shared_perturbation,
            )
            if c.perturbed_training:  # the agents train theta + eps_i itself, and act with it
                pop.actor_net.assign(pop.actor, self.members.start, self.perturbed_start)
            else:  # they act with theta + eps_i, fixed for the episode, and train theta_i
                self.pack.acting.fix(self.members, self.perturbed_start)
        first = []
        for i, env in enumerate(self.envs):
            obs, _ = env.reset(seed=None if self.counters.envs_seeded else self.env_seed + i)
            first.append(obs)
        self.counters.envs_seeded = True
        self.ou.reset()
        self.returns = np.zeros(n)
        self.lengths = np.zeros(n, dtype=np.int64)
        self.running[:] = True
        self.added_before = int(self.pack.buffers.added[self.ring])
        self.updates = 0
        return np.stack(first)

    def live(self) -> np.ndarray:
        """This step's acting agents (local indices): running ones, within the budget."""
        return np.flatnonzero(self.running)[: self.config.steps - self.counters.env_steps]

    def noisy(self, actions: np.ndarray) -> np.ndarray:
        """The actions this run's agents `[N, act]` take: `clip(pi(s) + OU, -1, 1)`, or,
        during the first `random_warmup` env steps, uniform random actions in [-1, 1]
        that ignore the actor (no noise is added to them)."""
        c = self.config
        if self.counters.env_steps < c.random_warmup:
            return self.np_random.uniform(-1.0, 1.0, actions.shape).astype(np.float32)
        if c.action_noise:
            actions = np.clip(actions + self.ou.sample(), -1.0, 1.0)
        if not np.isfinite(actions).all():
            raise DivergedError(
                f"the actor produced a non-finite action at env step {self.counters.env_steps}; "
                "lower the learning rates"
            )
        return actions

    @property
    def learns(self) -> bool:
        """Whether its agents update at this step: its buffer holds `learning_starts`."""
        return bool(self.pack.buffers.size[self.ring] >= max(self.config.learning_starts, 1))

    def count_step(self, idx: np.ndarray, rewards: np.ndarray, ended: np.ndarray) -> None:
        """The counters after one step of agents `idx` (local indices), once the step is
        stored: their returns and lengths, the env steps (one per agent) and agent steps
        (one per step), the updates they do at this step, and the agents whose episode
        ended (`ended`: terminated or truncated)."""
        self.returns[idx] += rewards
        self.lengths[idx] += 1
        self.counters.env_steps += idx.size
        self.counters.agent_steps += 1
        if self.learns:
            self.updates += idx.size
        self.running[idx[ended]] = False

    def end_episode(self, loss_sums: tuple[float, float]) -> EpisodeRecord:
        """Line 13: the best agent that stepped becomes the distributor (ties: lowest
        index); d and eq. (5) from its perturbed start actor. `loss_sums`: the critic's
        and the actor's losses summed over this episode's updates."""
        c, pop = self.config, self.pack.population
        complete = not self.running.any()  # False: the budget cut the episode short
        stepped = self.lengths > 0
        best = int(np.argmax(np.where(stepped, self.returns, -np.inf)))
        if c.param_noise and not c.adapt_every and self.perturbed_start is not None:
            assert self.start_actor is not None
            if c.distance_states == "episode":
                states = self.pack.buffers.states_since(self.ring, self.added_before)  # [G, obs]
            else:
                states = self.pack.buffers.sample(self.ring, 1, c.batch_size, self.generator).obs[0]
            self.counters.last_distance = distance(
                pop.actor_net,
                self.start_actor,
                pop.actor_net.select(self.perturbed_start, [best]),
                states,
            )
            self.counters.sigma = self._adapted(self.counters.last_distance)
        if c.agents > 1:
            pop.broadcast(self.members.start + best, self.members)
        critic_loss, actor_loss = (
            (loss_sums[0] / self.updates, loss_sums[1] / self.updates)
            if self.updates
            else (None, None)
        )
        self._check_finite(critic_loss, actor_loss)
        self.running[:] = False
        self.counters.last_return = float(self.returns[best])
        self.counters.episodes += 1
        return EpisodeRecord(
            index=self.counters.episodes - 1,
            env_steps=self.counters.env_steps,
            agent_steps=self.counters.agent_steps,
            wall_s=self.wall(),
            selected_agent=best,
            sigma=self.episode_sigma if c.param_noise else None,
            distance=self.counters.last_distance if c.param_noise else None,
            critic_loss=critic_loss,
            actor_loss=actor_loss,
            returns=self.returns.tolist(),
            lengths=self.lengths.tolist(),
            complete=complete,
        )

    def after_episode(self, record: EpisodeRecord) -> None:
        """Write the episode, then evaluate, stop, checkpoint or finish as due."""
        c, sink = self.config, self.sink
        assert sink is not None
        sink.episode(record)
        if self.counters.env_steps >= c.steps:
            # The final evaluation counts as the scheduled one when one is due, so a run
            # trained on from here evaluates where a run trained in one go does.
            while c.eval_every and self.counters.next_eval <= self.counters.env_steps:
                self.counters.next_eval += c.eval_every
            final = self.evaluate()
            sink.policy(self.snapshot("final", final.mean))
            if c.keep_checkpoint:
                sink.checkpoint(self.capture())
            self.end("finished")
            return
        if self.counters.env_steps >= self.counters.next_eval:
            while self.counters.next_eval <= self.counters.env_steps:
                self.counters.next_eval += c.eval_every
            self.evaluate()
        if self.pack.stop_requested:
            sink.checkpoint(self.capture())
            self.end("interrupted", f"interrupted at env step {self.counters.env_steps}")
            return
        if self.counters.env_steps >= self.counters.next_checkpoint:
            self.counters.next_checkpoint += c.checkpoint_every
            sink.checkpoint(self.capture())

    def end(self, status: str, message: str | None = None) -> None:
        """The run is over (finished, diverged) or paused (interrupted, with a checkpoint)."""
        self.status, self.message = status, message
        self.running[:] = False
        if self.sink is not None:
            self.sink.end(status, message)

    # ------------------------------------------------------------ the pieces
    def adapt_if_due(self) -> None:
        """`adapt_every` mode (as OpenAI baselines): d of a fresh perturbation on replay states."""
        c = self.config
        if not (
            c.param_noise and c.adapt_every and self.counters.env_steps >= self.counters.next_adapt
        ):
            return
        self.counters.next_adapt += c.adapt_every
        actor_net = self.pack.population.actor_net
        states = self.pack.buffers.sample(self.ring, 1, c.batch_size, self.generator).obs[0]
        theta = self.start_actor if c.agents > 1 else self.distributor()  # ddpg-param: live
        assert theta is not None
        tilde = perturb(actor_net, theta, self.counters.sigma, self.generator)
        self.counters.last_distance = distance(actor_net, theta, tilde, states)
        self.counters.sigma = self._adapted(self.counters.last_distance)

    def _adapted(self, d: float) -> float:
        c = self.config
        return adapt_sigma(
            self.counters.sigma,
            d,
            delta=c.delta,
            alpha=c.alpha,
            sigma_min=c.sigma_min,
            sigma_max=c.sigma_max,
        )

    def evaluate(self, actor: Tensor | None = None) -> EvalRecord:
        """Deterministic episodes of the distributor (or `actor`) on the pack's eval envs."""
        params = self.distributor() if actor is None else actor
        episodes = self.pack.evaluate(params, self.eval_seed, self.config.eval_episodes)
        n = self.counters
        record = EvalRecord(
            n.evals, n.env_steps, n.agent_steps, self.wall(), episodes.returns,
            episodes.lengths, episodes.upside_down,
        )  # fmt: skip
        self.counters.evals += 1
        self.counters.eval_history.append(record.mean)
        if self.sink is not None:
            self.sink.evaluation(record)
        if self.counters.best_eval is None or record.mean > self.counters.best_eval:
            self.counters.best_eval = record.mean
            self.best_snapshot = self.snapshot("best", record.mean, params)
            if self.sink is not None:
                self.sink.policy(self.best_snapshot)
        return record

    def snapshot(
        self, kind: str, eval_return: float | None, actor: Tensor | None = None
    ) -> PolicySnapshot:
        params = self.distributor() if actor is None else actor
        return PolicySnapshot(
            kind,
            self.counters.env_steps,
            eval_return,
            params.detach().cpu().numpy().astype(np.float32).copy(),
            self.info_layout,
        )

    @property
    def info_layout(self) -> dict[str, Any]:
        i: EnvInfo = self.info
        return {
            "format": POLICY_FORMAT,
            "env_id": i.env_id,
            "obs_dim": i.obs_dim,
            "act_dim": i.act_dim,
            "hidden": self.config.hidden,
            "low": i.low.tolist(),
            "high": i.high.tolist(),
        }

    def _check_finite(self, *losses: float | None) -> None:
        pop = self.pack.population
        for name, value in zip(("critic loss", "actor loss"), losses, strict=True):
            if value is not None and not np.isfinite(value):
                raise DivergedError(
                    f"the {name} became non-finite by env step {self.counters.env_steps}; "
                    "lower the learning rates"
                )
        for name, net in (("actor", pop.actor_net), ("critic", pop.critic_net)):
            mine = net.select(getattr(pop, name), list(self.members))
            if not torch.isfinite(mine).all():
                raise DivergedError(
                    f"the {name} parameters became non-finite by env step "
                    f"{self.counters.env_steps}; lower the learning rates"
                )

    def distributor(self) -> Tensor:
        """The run's first agent's actor as a one-member buffer (after a selection every
        agent of the run holds it; with one agent it is the live actor)."""
        pop = self.pack.population
        return pop.actor_net.select(pop.actor, [self.members.start])

    def wall(self) -> float:
        return self.wall_before + time.perf_counter() - self.pack.started

    def report(self) -> None:
        if self.progress is None:
            return
        wall = self.wall()
        self.progress(
            Progress(
                self.counters.env_steps,
                self.config.steps,
                self.counters.episodes,
                self.counters.last_return,
                self.counters.sigma if self.config.param_noise else None,
                self.counters.env_steps / wall if wall > 0 else 0.0,
            )
        )

    def result(self) -> TrainResult:
        return TrainResult(
            self.status,
            self.message,
            self.counters.env_steps,
            self.counters.agent_steps,
            self.counters.episodes,
            self.wall(),
            self.counters.eval_history[-1] if self.status == "finished" else None,
            self.counters.best_eval,
            list(self.counters.eval_history),
            dict(self.pack.clock.totals),
        )

    # ------------------------------------------------------------ checkpoints
    def capture(self) -> dict[str, Any]:
        """Everything the run's future depends on, at an episode boundary (CPU tensors).

        Its agents' networks and Adam states (one-member rows, so the run can resume at
        any place of any pack), its replay ring, OU state, every random generator (torch,
        numpy, OU, each training env's) and its counters. The eval envs need none: every
        evaluation resets them with fixed seeds.
        """
        pop, best = self.pack.population, self.best_snapshot
        return {
            "format": CHECKPOINT_FORMAT,
            "agents": [
                {k: v.detach().cpu().clone() for k, v in pop.agent(e).items()} for e in self.members
            ],
            "buffer": self.pack.buffers.state_dict(self.ring),
            "ou": torch.from_numpy(self.ou.state.copy()),
            "ou_generator": self.ou.rng.bit_generator.state,
            "torch_generator": self.generator.get_state(),
            "numpy_generator": self.np_random.bit_generator.state,
            "envs": [env.unwrapped.np_random.bit_generator.state for env in self.envs],
            "counters": asdict(self.counters),
            "wall_s": self.wall(),
            "best_snapshot": None
            if best is None
            else {
                "env_steps": best.env_steps,
                "eval_return": best.eval_return,
                "params": torch.from_numpy(best.params.copy()),
            },
        }

    def restore(self, state: dict[str, Any]) -> None:
        """Put the run back where `capture` found it (a fresh run of a fresh pack)."""
        if state.get("format") != CHECKPOINT_FORMAT:
            raise MddpgError(
                "the checkpoint was written by another mddpg version; it cannot "
                "be resumed (train a new run)."
            )
        pop = self.pack.population
        for e, tensors in zip(self.members, state["agents"], strict=True):
            pop.set_agent(e, {k: v.to(pop.actor.device) for k, v in tensors.items()})
        self.pack.buffers.load_state_dict(self.ring, state["buffer"])
        self.ou.state[:] = state["ou"].numpy()
        self.ou.rng.bit_generator.state = state["ou_generator"]
        self.generator.set_state(state["torch_generator"])
        self.np_random.bit_generator.state = state["numpy_generator"]
        for env, env_state in zip(self.envs, state["envs"], strict=True):
            env.unwrapped.np_random.bit_generator.state = env_state
        self.counters = Counters(**state["counters"])
        c = self.config  # a run continued to a larger budget keeps its schedule
        if not c.eval_every:
            self.counters.next_eval = c.steps + 1
        if not c.checkpoint_every:
            self.counters.next_checkpoint = c.steps + 1
        self.wall_before = state["wall_s"]
        best = state["best_snapshot"]
        self.best_snapshot = (
            None
            if best is None
            else PolicySnapshot(
                "best", best["env_steps"], best["eval_return"], best["params"].numpy(),
                self.info_layout,
            )
        )  # fmt: skip

    def close(self) -> None:
        for env in self.envs:
            env.close()
