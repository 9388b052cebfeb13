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
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor

from mddpg_cli.checkpoints import capture
from mddpg_cli.config import TrainConfig
from mddpg_cli.envs import EnvInfo, make_env
from mddpg_cli.errors import DivergedError
from mddpg_cli.noise import OUNoise, adapt_sigma, distance, perturb
from mddpg_cli.records import (
    POLICY_FORMAT,
    EpisodeRecord,
    EvalRecord,
    MetricsSink,
    PolicySnapshot,
    Progress,
    TrainResult,
)

if TYPE_CHECKING:
    from mddpg_cli.trainer import Pack


def _seeds(seed: int, count: int) -> list[int]:
    """Independent child seeds of the run seed, one per random stream."""
    return [int(s.generate_state(1)[0]) for s in np.random.SeedSequence(seed).spawn(count)]


def eval_seed_of(seed: int) -> int:
    """The first reset seed of a run's evaluations (the k-th episode resets with it + k)."""
    return _seeds(seed, 6)[4]


class Run:
    """One run of a pack. Its agents are the population's members `members`; its buffer
    is ring `ring`."""

    def __init__(self, config: TrainConfig, ring: int, first: int, pack: Pack) -> None:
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
        # Parameter noise: sigma, the distributor and the perturbed actors this episode
        # started from, and the last measured d.
        self.sigma = c.sigma0
        self.episode_sigma = c.sigma0
        self.start_actor: Tensor | None = None
        self.perturbed_start: Tensor | None = None
        self.last_distance: float | None = None
        self.next_adapt = c.adapt_every
        # The clocks, and this episode's returns and lengths per agent.
        self.env_steps = 0
        self.agent_steps = 0
        self.episodes = 0
        self.updates = 0  # agent updates this episode
        self.returns = np.zeros(c.agents)
        self.lengths = np.zeros(c.agents, dtype=np.int64)
        self.running = np.zeros(c.agents, dtype=bool)  # agents still in this episode
        self.added_before = 0  # the ring's transitions before this episode
        self.envs_seeded = False
        # Evaluations and checkpoints.
        self.evals = 0
        self.next_eval = c.eval_every if c.eval_every else c.steps + 1
        self.next_checkpoint = c.checkpoint_every or c.steps + 1
        self.best_eval: float | None = None
        self.eval_history: list[float] = []
        self.last_return: float | None = None
        self.best_snapshot: PolicySnapshot | None = None
        self.status = "running"  # then finished, interrupted or diverged (the database's words)
        self.message: str | None = None
        self.wall_before = 0.0  # wall time of earlier sessions of a resumed run
        self.sink: MetricsSink | None = None
        self.progress: Callable[[Progress], None] | None = None

    @property
    def training(self) -> bool:
        return self.status == "running"

    # ------------------------------------------------------------ Algorithm 1
    def start_episode(self) -> np.ndarray:
        """Lines 1-5: theta of the distributor, each agent's theta + eps_i, env resets.
        Returns the agents' first observations `[N, obs]`."""
        c, pop, n = self.config, self.pack.population, self.config.agents
        self.start_actor = self.distributor().clone()  # one-member buffer
        self.episode_sigma = self.sigma
        self.perturbed_start = None
        if c.param_noise:
            self.perturbed_start = perturb(
                pop.actor_net,
                pop.actor_net.repeat(self.start_actor, n),
                self.sigma,
                self.generator,
                shared=c.shared_perturbation,
            )
            if c.perturbed_training:  # the agents train theta + eps_i itself, and act with it
                pop.actor_net.assign(pop.actor, self.members.start, self.perturbed_start)
            else:  # they act with theta + eps_i, fixed for the episode, and train theta_i
                self.pack.acting.fix(self.members, self.perturbed_start)
        first = []
        for i, env in enumerate(self.envs):
            obs, _ = env.reset(seed=None if self.envs_seeded else self.env_seed + i)
            first.append(obs)
        self.envs_seeded = True
        self.ou.reset()
        self.returns = np.zeros(n)
        self.lengths = np.zeros(n, dtype=np.int64)
        self.running[:] = True
        self.added_before = int(self.pack.buffers.added[self.ring])
        self.updates = 0
        return np.stack(first)

    def live(self) -> np.ndarray:
        """This step's acting agents (local indices): running ones, within the budget."""
        return np.flatnonzero(self.running)[: self.config.steps - self.env_steps]

    def noisy(self, actions: np.ndarray) -> np.ndarray:
        """The actions this run's agents `[N, act]` take: `clip(pi(s) + OU, -1, 1)`, or,
        during the first `random_warmup` env steps, uniform random actions in [-1, 1]
        that ignore the actor (no noise is added to them)."""
        c = self.config
        if self.env_steps < c.random_warmup:
            return self.np_random.uniform(-1.0, 1.0, actions.shape).astype(np.float32)
        if c.action_noise:
            actions = np.clip(actions + self.ou.sample(), -1.0, 1.0)
        if not np.isfinite(actions).all():
            raise DivergedError(
                f"the actor produced a non-finite action at env step {self.env_steps}; "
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
        self.env_steps += idx.size
        self.agent_steps += 1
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
            self.last_distance = distance(
                pop.actor_net,
                self.start_actor,
                pop.actor_net.select(self.perturbed_start, [best]),
                states,
            )
            self.sigma = self._adapted(self.last_distance)
        if c.agents > 1:
            pop.broadcast(self.members.start + best, self.members)
        critic_loss, actor_loss = (
            (loss_sums[0] / self.updates, loss_sums[1] / self.updates)
            if self.updates
            else (None, None)
        )
        self._check_finite(critic_loss, actor_loss)
        self.running[:] = False
        self.last_return = float(self.returns[best])
        self.episodes += 1
        return EpisodeRecord(
            index=self.episodes - 1,
            env_steps=self.env_steps,
            agent_steps=self.agent_steps,
            wall_s=self.wall(),
            selected_agent=best,
            sigma=self.episode_sigma if c.param_noise else None,
            distance=self.last_distance if c.param_noise else None,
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
        if self.env_steps >= c.steps:
            # The final evaluation counts as the scheduled one when one is due, so a run
            # trained on from here evaluates where a run trained in one go does.
            while c.eval_every and self.next_eval <= self.env_steps:
                self.next_eval += c.eval_every
            final = self.evaluate()
            sink.policy(self.snapshot("final", final.mean))
            if c.keep_checkpoint:
                sink.checkpoint(capture(self))
            self.end("finished")
            return
        if self.env_steps >= self.next_eval:
            while self.next_eval <= self.env_steps:
                self.next_eval += c.eval_every
            self.evaluate()
        if self.pack.stop_requested:
            sink.checkpoint(capture(self))
            self.end("interrupted", f"interrupted at env step {self.env_steps}")
            return
        if self.env_steps >= self.next_checkpoint:
            self.next_checkpoint += c.checkpoint_every
            sink.checkpoint(capture(self))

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
        if not (c.param_noise and c.adapt_every and self.env_steps >= self.next_adapt):
            return
        self.next_adapt += c.adapt_every
        actor_net = self.pack.population.actor_net
        states = self.pack.buffers.sample(self.ring, 1, c.batch_size, self.generator).obs[0]
        theta = self.start_actor if c.agents > 1 else self.distributor()  # ddpg-param: live
        assert theta is not None
        tilde = perturb(actor_net, theta, self.sigma, self.generator)
        self.last_distance = distance(actor_net, theta, tilde, states)
        self.sigma = self._adapted(self.last_distance)

    def _adapted(self, d: float) -> float:
        c = self.config
        return adapt_sigma(
            self.sigma,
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
        record = EvalRecord(
            self.evals, self.env_steps, self.agent_steps, self.wall(), episodes.returns,
            episodes.lengths, episodes.upside_down,
        )  # fmt: skip
        self.evals += 1
        self.eval_history.append(record.mean)
        if self.sink is not None:
            self.sink.evaluation(record)
        if self.best_eval is None or record.mean > self.best_eval:
            self.best_eval = record.mean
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
            self.env_steps,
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
                    f"the {name} became non-finite by env step {self.env_steps}; "
                    "lower the learning rates"
                )
        for name, net in (("actor", pop.actor_net), ("critic", pop.critic_net)):
            mine = net.select(getattr(pop, name), list(self.members))
            if not torch.isfinite(mine).all():
                raise DivergedError(
                    f"the {name} parameters became non-finite by env step {self.env_steps}; "
                    "lower the learning rates"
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
                self.env_steps,
                self.config.steps,
                self.episodes,
                self.last_return,
                self.sigma if self.config.param_noise else None,
                self.env_steps / wall if wall > 0 else 0.0,
            )
        )

    def result(self) -> TrainResult:
        return TrainResult(
            self.status,
            self.message,
            self.env_steps,
            self.agent_steps,
            self.episodes,
            self.wall(),
            self.eval_history[-1] if self.status == "finished" else None,
            self.best_eval,
            list(self.eval_history),
            dict(self.pack.clock.totals),
        )

    def close(self) -> None:
        for env in self.envs:
            env.close()
