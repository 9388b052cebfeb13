"""The training loop: Algorithm 1 of the paper, with ddpg and ddpg-param as N = 1.

Per episode (DESIGN.md section 1, "multi, Algorithm 1 made exact"):
  1-2. the distributor's weights are in every running agent (broadcast at the
       end of the previous episode);
  3.   with parameter noise each agent draws its own eps_i and acts with the
       fixed theta + eps_i while it trains its unperturbed theta_i;
  4-5. every agent that is not done acts `pi_i(s) (+ OU_i)`, its transition goes
       into the one shared buffer, and it does one update on its own mini-batch;
       a done agent stops stepping and updating;
  6.   the agent with the highest episode return becomes the distributor, d is
       measured between the distributor's start actor and the selected agent's
       perturbed start actor on the states visited this episode, and sigma
       adapts by eq. (5).
ddpg (OU noise, no parameter noise) and ddpg-param (parameter noise, no OU) are
the same loop with one agent. The budget counts the environment steps of all
agents; if it ends inside an episode, that episode ends there.

The trainer never prints and never touches SQL: it reports to a `MetricsSink`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from mddpg_cli.buffer import ReplayBuffer
from mddpg_cli.config import TrainConfig
from mddpg_cli.envs import EnvInfo, make_env
from mddpg_cli.errors import DivergedError, MddpgError
from mddpg_cli.memory import keep_freed_memory
from mddpg_cli.noise import OUNoise, adapt_sigma, distance, perturb
from mddpg_cli.population import PRECISIONS, Hyper, Population
from mddpg_cli.records import (
    POLICY_FORMAT,
    EpisodeRecord,
    EvalRecord,
    MetricsSink,
    PolicySnapshot,
)


@dataclass(frozen=True)
class Progress:
    env_steps: int
    budget: int
    episodes: int
    last_return: float | None
    sigma: float | None
    steps_per_s: float


@dataclass
class TrainResult:
    env_steps: int
    agent_steps: int
    episodes: int
    wall_s: float
    final_eval: float | None
    best_eval: float | None
    evals: list[float] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)  # seconds per Stopwatch lap name


class Stopwatch:
    """Where a run's time goes: each `lap` charges the time since the last one to a name."""

    def __init__(self) -> None:
        self.totals: dict[str, float] = {}
        self.last = time.perf_counter()

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.totals[name] = self.totals.get(name, 0.0) + now - self.last
        self.last = now


CHECKPOINT_FORMAT = "mddpg-checkpoint-v1"
_COUNTERS = (
    "sigma",
    "env_steps",
    "agent_steps",
    "episodes",
    "evals",
    "next_eval",
    "next_adapt",
    "next_checkpoint",
    "best_eval",
    "eval_history",
    "last_return",
    "last_distance",
    "envs_seeded",
)


class StopRequested(KeyboardInterrupt):
    """The run stopped at an episode end after `request_stop` (Ctrl-C, SIGTERM)."""


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise MddpgError("--device cuda asked for, but torch sees no CUDA GPU; use --device cpu.")
    return torch.device(name)


def _seeds(seed: int, count: int) -> list[int]:
    """Independent child seeds of the run seed, one per random stream."""
    return [int(s.generate_state(1)[0]) for s in np.random.SeedSequence(seed).spawn(count)]


class Trainer:
    def __init__(self, config: TrainConfig) -> None:
        c = config.resolved()
        self.config = c
        self.device = resolve_device(c.device)
        if c.threads:
            torch.set_num_threads(c.threads)
        keep_freed_memory()  # no page faults on every update's fresh tensors
        init_seed, torch_seed, numpy_seed, self.env_seed, self.eval_seed = _seeds(c.seed, 5)
        self.agents = c.agents
        self.envs = []
        for _ in range(self.agents):
            env, self.info = make_env(c.env, max_episode_steps=c.max_episode_steps)
            self.envs.append(env)
        self.eval_env, _ = make_env(c.env, max_episode_steps=c.max_episode_steps)
        self.generator = torch.Generator(device=self.device).manual_seed(torch_seed)
        self.np_random = np.random.default_rng(numpy_seed)
        self.population = Population(
            self.info.obs_dim,
            self.info.act_dim,
            self.agents,
            hidden=c.hidden,
            critic_layer_norm=c.critic_layer_norm,
            final_init=c.final_init,
            hyper=Hyper(c.gamma, c.tau, c.actor_lr, c.critic_lr),
            generator=torch.Generator().manual_seed(init_seed),
            device=self.device,
            precision=PRECISIONS[c.precision],
        )
        self.buffer = ReplayBuffer(
            min(c.buffer_size, c.steps), self.info.obs_dim, self.info.act_dim, self.device
        )
        self.ou = OUNoise(
            self.agents,
            self.info.act_dim,
            theta=c.ou_theta,
            sigma=c.ou_sigma,
            dt=c.ou_dt,
            generator=self.generator,
            device=self.device,
        )
        self.sigma = c.sigma0
        self.env_steps = 0
        self.agent_steps = 0
        self.episodes = 0
        self.evals = 0
        self.next_eval = c.eval_every if c.eval_every else c.steps + 1
        self.next_adapt = c.adapt_every
        self.best_eval: float | None = None
        self.eval_history: list[float] = []
        self.last_return: float | None = None
        self.last_distance: float | None = None
        self.envs_seeded = False
        self.next_checkpoint = c.checkpoint_every or c.steps + 1
        self.best_snapshot: PolicySnapshot | None = None
        self.stop_requested = False
        self.wall_before = 0.0  # wall time of earlier sessions of a resumed run
        self.started = time.perf_counter()
        self.clock = Stopwatch()

    def request_stop(self) -> None:
        """Finish the current episode, save a checkpoint, then raise `StopRequested`."""
        self.stop_requested = True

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

    def close(self) -> None:
        for env in [*self.envs, self.eval_env]:
            env.close()

    # ---------------------------------------------------------------- the run
    def run(
        self, sink: MetricsSink, progress: Callable[[Progress], None] | None = None
    ) -> TrainResult:
        self.sink = sink
        self.progress = progress
        self.started = time.perf_counter()
        self.clock = Stopwatch()
        while self.env_steps < self.config.steps:
            record = self._episode()
            self.clock.lap("other")
            sink.episode(record)
            self.clock.lap("log")
            if self.stop_requested:
                sink.checkpoint(self.state_dict())
                raise StopRequested(f"stopped at env step {self.env_steps}")
            if self.env_steps >= self.next_checkpoint and self.env_steps < self.config.steps:
                self.next_checkpoint += self.config.checkpoint_every
                sink.checkpoint(self.state_dict())
                self.clock.lap("log")
            self._report()
        self.clock.lap("other")
        final = self._evaluate(self._distributor())
        sink.policy(self._snapshot("final", final.mean))
        self.clock.lap("eval")
        return TrainResult(
            self.env_steps,
            self.agent_steps,
            self.episodes,
            self._wall(),
            final.mean,
            self.best_eval,
            list(self.eval_history),
            dict(self.clock.totals),
        )

    def _episode(self) -> EpisodeRecord:
        c, pop, n = self.config, self.population, self.agents
        # Algorithm 1 lines 2-3: theta of the distributor, and each agent's theta + eps_i.
        start_actor = self._distributor().clone()  # one-member buffer
        sigma = self.sigma
        perturbed_start: Tensor | None = None
        acting = pop.actor  # ddpg acts with its live actor
        if c.param_noise:
            perturbed_start = perturb(
                pop.actor_net,
                pop.actor_net.repeat(start_actor, n),
                sigma,
                self.generator,
                shared=c.shared_perturbation,
            )
            if c.perturbed_training:
                pop.actor.copy_(perturbed_start)
            else:
                acting = perturbed_start  # fixed for the episode; theta_i trains
        # Evaluation during an episode uses the distributor of the episode's start.
        eval_actor = start_actor if n > 1 else pop.actor  # ddpg: its live actor

        # Line 5: each agent resets its own env copy.
        obs = np.stack([self._reset(i) for i in range(n)])  # [E, obs]
        self.envs_seeded = True
        self.ou.reset()
        returns = np.zeros(n)
        lengths = np.zeros(n, dtype=np.int64)
        running = np.ones(n, dtype=bool)
        added_before = self.buffer.added
        critic_loss_sum = torch.zeros((), device=self.device)
        actor_loss_sum = torch.zeros((), device=self.device)
        updates = 0

        # Line 6: until every agent is done (or the budget ends).
        while True:
            live = np.flatnonzero(running)[: c.steps - self.env_steps]
            if live.size == 0:
                break
            actions = self._actions(acting, obs)  # [E, act] in [-1, 1]
            self.clock.lap("act")
            next_obs = np.empty((live.size, self.info.obs_dim), dtype=np.float32)
            rewards = np.empty(live.size)
            terminated = np.zeros(live.size, dtype=bool)
            for j, i in enumerate(live):
                o, r, term, trunc, _ = self.envs[i].step(self.info.to_env(actions[i]))
                next_obs[j], rewards[j], terminated[j] = o, r, term
                if term or trunc:
                    running[i] = False
            self.clock.lap("env")
            self.buffer.add(obs[live], actions[live], rewards, next_obs, terminated)
            returns[live] += rewards
            lengths[live] += 1
            obs[live] = next_obs
            self.env_steps += live.size
            self.agent_steps += 1
            self.clock.lap("buffer")

            # Lines 11-12: each agent that stepped updates on its own mini-batch.
            if self.buffer.size >= max(c.learning_starts, 1):
                batch = self.buffer.sample(live.size, c.batch_size, self.generator)
                subset = None if live.size == n else torch.as_tensor(live, device=self.device)
                self.clock.lap("sample")
                critic_loss, actor_loss = pop.update(batch, subset)
                self.clock.lap("update")
                critic_loss_sum += critic_loss.sum()
                actor_loss_sum += actor_loss.sum()
                updates += live.size
            if c.param_noise and c.adapt_every and self.env_steps >= self.next_adapt:
                self.next_adapt += c.adapt_every
                self._adapt(eval_actor, self.buffer.sample(1, c.batch_size, self.generator).obs[0])
            if self.env_steps >= self.next_eval and self.env_steps < c.steps:
                self.next_eval += c.eval_every
                self.clock.lap("other")
                self._evaluate(eval_actor)
                self.clock.lap("eval")
            if self.agent_steps % 100 == 0:
                self._report()

        # Line 13: the best agent becomes the distributor (ties: lowest index).
        best = int(np.argmax(returns))
        if c.param_noise and not c.adapt_every and perturbed_start is not None:
            if c.distance_states == "episode":
                states = self.buffer.states_since(added_before)  # [G, obs], G = sum K_i
            else:
                states = self.buffer.sample(1, c.batch_size, self.generator).obs[0]
            self.last_distance = distance(
                pop.actor_net, start_actor, pop.actor_net.select(perturbed_start, [best]), states
            )
            self.sigma = self._adapted(self.last_distance)
        if n > 1:
            pop.broadcast(best)

        critic_loss_mean = float(critic_loss_sum) / updates if updates else None
        actor_loss_mean = float(actor_loss_sum) / updates if updates else None
        self._check_finite(critic_loss_mean, actor_loss_mean)
        self.last_return = float(returns[best])
        self.episodes += 1
        return EpisodeRecord(
            index=self.episodes - 1,
            env_steps=self.env_steps,
            agent_steps=self.agent_steps,
            wall_s=self._wall(),
            selected_agent=best,
            sigma=sigma if c.param_noise else None,
            distance=self.last_distance if c.param_noise else None,
            critic_loss=critic_loss_mean,
            actor_loss=actor_loss_mean,
            returns=returns.tolist(),
            lengths=lengths.tolist(),
        )

    # ------------------------------------------------------------ the pieces
    def _reset(self, i: int) -> np.ndarray:
        seed = None if self.envs_seeded else self.env_seed + i
        obs, _ = self.envs[i].reset(seed=seed)
        return np.asarray(obs, dtype=np.float32)

    def _actions(self, acting: Tensor, obs: np.ndarray) -> np.ndarray:
        """`clip(pi(s) + OU, -1, 1)` for every agent (uniform during `random_warmup`)."""
        c = self.config
        if self.env_steps < c.random_warmup:
            return self.np_random.uniform(-1.0, 1.0, (self.agents, self.info.act_dim)).astype(
                np.float32
            )
        obs_t = torch.as_tensor(obs, device=self.device)
        actions = self.population.act(acting, obs_t)  # [E, act]
        if c.action_noise:
            actions = (actions + self.ou.sample()).clamp_(-1.0, 1.0)
        result = actions.cpu().numpy()
        if not np.isfinite(result).all():
            raise DivergedError(
                f"the actor produced a non-finite action at env step {self.env_steps}; "
                "lower the learning rates"
            )
        return result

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

    def _adapt(self, theta: Tensor, states: Tensor) -> None:
        """`adapt_every` mode (as OpenAI baselines): d of a fresh perturbation on replay states."""
        tilde = perturb(self.population.actor_net, theta, self.sigma, self.generator)
        self.last_distance = distance(self.population.actor_net, theta, tilde, states)
        self.sigma = self._adapted(self.last_distance)

    def _evaluate(self, actor: Tensor) -> EvalRecord:
        """Deterministic episodes of the unperturbed `actor` `[1, P]` on the eval env."""
        c = self.config
        returns = []
        for k in range(c.eval_episodes):
            o, _ = self.eval_env.reset(seed=self.eval_seed + k)
            total, done = 0.0, False
            while not done:
                obs_t = torch.as_tensor(
                    np.asarray(o, dtype=np.float32), device=self.device
                ).unsqueeze(0)
                action = self.population.act(actor, obs_t)[0].cpu().numpy()
                o, r, term, trunc, _ = self.eval_env.step(self.info.to_env(action))
                total += float(r)
                done = term or trunc
            returns.append(total)
        record = EvalRecord(self.evals, self.env_steps, self.agent_steps, self._wall(), returns)
        self.evals += 1
        self.eval_history.append(record.mean)
        self.sink.evaluation(record)
        if self.best_eval is None or record.mean > self.best_eval:
            self.best_eval = record.mean
            self.best_snapshot = self._snapshot("best", record.mean, actor)
            self.sink.policy(self.best_snapshot)
        return record

    def _snapshot(
        self, kind: str, eval_return: float | None, actor: Tensor | None = None
    ) -> PolicySnapshot:
        params = self._distributor() if actor is None else actor
        return PolicySnapshot(
            kind,
            self.env_steps,
            eval_return,
            params.detach().cpu().numpy().astype(np.float32).copy(),
            self.info_layout,
        )

    def _check_finite(self, *losses: float | None) -> None:
        pop = self.population
        for name, value in zip(("critic loss", "actor loss"), losses, strict=True):
            if value is not None and not np.isfinite(value):
                raise DivergedError(
                    f"the {name} became non-finite by env step {self.env_steps}; "
                    "lower the learning rates"
                )
        for name in ("actor", "critic"):
            if not torch.isfinite(getattr(pop, name)).all():
                raise DivergedError(
                    f"the {name} parameters became non-finite by env step {self.env_steps}; "
                    "lower the learning rates"
                )

    def _distributor(self) -> Tensor:
        """Agent 0's actor as a one-member buffer (after a selection every agent holds it)."""
        pop = self.population
        return pop.actor if self.agents == 1 else pop.actor_net.select(pop.actor, [0])

    def _wall(self) -> float:
        return self.wall_before + time.perf_counter() - self.started

    # ------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:
        """Everything the run's future depends on, at an episode boundary (CPU tensors).

        Networks, Adam state, the replay buffer, OU state, sigma, every random
        generator (torch, numpy, each training env's) and the counters. The eval env
        needs none: every evaluation resets it with fixed seeds.
        """
        b = self.buffer
        return {
            "format": CHECKPOINT_FORMAT,
            "population": {
                k: v.detach().cpu().clone() for k, v in self.population.tensors().items()
            },
            "buffer": {
                "obs": b.obs[: b.size].cpu(),
                "act": b.act[: b.size].cpu(),
                "rew": b.rew[: b.size].cpu(),
                "next_obs": b.next_obs[: b.size].cpu(),
                "terminated": b.terminated[: b.size].cpu(),
                "pos": b.pos,
                "size": b.size,
                "added": b.added,
            },
            "ou": self.ou.state.cpu().clone(),
            "torch_generator": self.generator.get_state(),
            "numpy_generator": self.np_random.bit_generator.state,
            "envs": [env.unwrapped.np_random.bit_generator.state for env in self.envs],
            "counters": {name: getattr(self, name) for name in _COUNTERS},
            "wall_s": self._wall(),
            "best_snapshot": None
            if self.best_snapshot is None
            else {
                "env_steps": self.best_snapshot.env_steps,
                "eval_return": self.best_snapshot.eval_return,
                "params": torch.from_numpy(self.best_snapshot.params.copy()),
            },
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state.get("format") != CHECKPOINT_FORMAT:
            raise MddpgError(
                "the checkpoint was written by another mddpg version; it cannot "
                "be resumed (train a new run)."
            )
        self.population.load({k: v.to(self.device) for k, v in state["population"].items()})
        b, saved = self.buffer, state["buffer"]
        for name in ("obs", "act", "rew", "next_obs", "terminated"):
            getattr(b, name)[: saved["size"]] = saved[name].to(self.device)
        b.pos, b.size, b.added = saved["pos"], saved["size"], saved["added"]
        self.ou.state.copy_(state["ou"].to(self.device))
        self.generator.set_state(state["torch_generator"])
        self.np_random.bit_generator.state = state["numpy_generator"]
        for env, env_state in zip(self.envs, state["envs"], strict=True):
            env.unwrapped.np_random.bit_generator.state = env_state
        for name, value in state["counters"].items():
            setattr(self, name, value)
        self.wall_before = state["wall_s"]
        best = state["best_snapshot"]
        self.best_snapshot = (
            None
            if best is None
            else PolicySnapshot(
                "best",
                best["env_steps"],
                best["eval_return"],
                best["params"].numpy(),
                self.info_layout,
            )
        )

    def _report(self) -> None:
        if self.progress is None:
            return
        wall = self._wall()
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
