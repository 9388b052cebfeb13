"""The training loop: Algorithm 1 of the paper, for a pack of runs trained as one batch.

A pack is K runs of one env with the same network shapes (any mix of ddpg,
ddpg-param and multi, any seeds), trained in one process over one population of
E = sum of their agents. `mddpg train` is a pack of one. Everything a run owns
stays its own (`run.Run`): env copies, replay ring, OU noise, sigma, random
generators, eval seeds, counters, budget, distributor, database row and checkpoint.
So a run draws the same random numbers in a pack as alone, and Algorithm 1 holds
per run:

`Run.start_episode` (lines 1-5): the distributor's weights are in every running
    agent (broadcast at the previous episode's end); with parameter noise each
    agent draws its own eps_i and acts with the fixed theta + eps_i while it trains
    its unperturbed theta_i; each agent resets its own env copy.
`Pack.step` (lines 6-12), in three parts:
    `_collect`: every agent of every run that is not done acts `pi_i(s) (+ OU_i)`,
        steps its env copy and stores its transition in its run's buffer;
    `_learn`: each of them does one update on its own mini-batch from that buffer,
        all in one batched update (a done agent stops stepping and updating);
    `_end_episodes`: the runs whose episode is over end it and start the next.
`Run.end_episode` (line 13): the agent with the highest episode return becomes the
    distributor, d is measured between the distributor's start actor and the
    selected agent's perturbed start actor on the states visited this episode,
    and sigma adapts by eq. (5).

Episode ends are per run: a run whose episode ends selects, adapts and broadcasts
within its own agents and starts its next episode while the others go on. The
budget counts the environment steps of all of a run's agents; if it ends inside an
episode, that episode ends there (the record says it was cut short), and the
selection runs among the agents that stepped in it.

Evaluations run at episode ends, after the selection: the first episode end at or
after each `eval_every` mark, placed at the env steps it ran at, on the policy that
is current then (multi's new distributor, the baselines' live actor).

The trainer never prints and never touches SQL: each run reports to its `MetricsSink`.
"""

from __future__ import annotations

import functools
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from mddpg_cli.buffer import ReplayBuffers
from mddpg_cli.config import TrainConfig
from mddpg_cli.envs import make_env, upside_down_probe
from mddpg_cli.errors import DivergedError, MddpgError
from mddpg_cli.memory import keep_freed_memory
from mddpg_cli.population import PRECISIONS, Hyper, Population
from mddpg_cli.records import EvalEpisodes, MetricsSink, Progress, TrainResult
from mddpg_cli.run import Run

# A compiled pack gathers a size of live agents (compiling its graph: 1-4 s on a warm
# inductor cache, about 20 s on a cold one) only once it has met that size this often;
# until then, and for sizes met a few times only (the step where a budget ends inside a
# loop step, the first learning step), it computes every agent and steps the live ones,
# which gives the same bits.
GATHER_AFTER = 100

# Settings that enter the batched update or the process: the runs of one pack share them.
# Everything else (method, seed, agents, budget, noise, schedules) is each run's own.
PACK_KEYS = (
    "env",
    "hidden",
    "critic_layer_norm",
    "final_init",
    "batch_size",
    "gamma",
    "tau",
    "actor_lr",
    "critic_lr",
    "precision",
    "compile",
    "device",
    "threads",
)


def pack_key(config: TrainConfig) -> tuple[Any, ...]:
    return tuple(getattr(config, name) for name in PACK_KEYS)


class Stopwatch:
    """Where a pack's time goes: each `lap` charges the time since the last one to a name."""

    def __init__(self) -> None:
        self.totals: dict[str, float] = {}
        self.last = time.perf_counter()

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.totals[name] = self.totals.get(name, 0.0) + now - self.last
        self.last = now


class StopRequested(KeyboardInterrupt):
    """The pack stopped at its runs' episode ends after `request_stop` (Ctrl-C, SIGTERM)."""


def torch_device(name: str) -> torch.device:
    """The torch device of the `device` setting (auto: CUDA where torch sees a GPU)."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise MddpgError("--device cuda asked for, but torch sees no CUDA GPU; use --device cpu.")
    return torch.device(name)


@dataclass
class Acting:
    """The agents of one run that act at this step (local indices `idx`)."""

    run: Run
    idx: np.ndarray


class ActingWeights:
    """The actor each member acts with, in one place: its live actor (ddpg, and
    parameter noise with perturbed training) or its theta + eps_i, fixed for the
    episode (parameter noise)."""

    def __init__(self, population: Population, runs: list[Run]) -> None:
        self.population = population
        self.fixed = population.actor.clone()  # theta + eps_i of the members that act fixed
        live = [not r.config.param_noise or r.config.perturbed_training for r in runs]
        self.all_live = all(live)
        self.live_mask: Tensor | None = None  # per parameter: the member acts live
        if any(live) and not all(live):
            mask = torch.zeros(population.agents, dtype=torch.bool)
            for run, follows in zip(runs, live, strict=True):
                mask[run.members.start : run.members.stop] = follows
            net = population.actor_net
            rows = mask[:, None].expand(-1, net.size).float()
            self.live_mask = net.from_rows(rows).bool().to(population.actor.device)

    def fix(self, members: range, weights: Tensor) -> None:
        """`members` act with `weights` (theta + eps_i) until fixed again."""
        self.population.actor_net.assign(self.fixed, members.start, weights)

    def current(self) -> Tensor:
        pop = self.population
        if self.all_live:
            return pop.actor
        if self.live_mask is None:
            return self.fixed
        return torch.where(self.live_mask, pop.actor, self.fixed)


class Pack:
    """K runs of one env trained over one population of E = sum of their agents."""

    def __init__(self, configs: list[TrainConfig]) -> None:
        """`configs` resolved once, where they were built (`settings.resolve`, or
        `build_config` of settings by name): a pack fills no automatic value of its own."""
        if not all(c.is_resolved for c in configs):
            raise ValueError("a pack trains resolved configs: make them with settings.resolve")
        if not configs:
            raise MddpgError("a pack needs at least one run.")
        c = configs[0]
        for other in configs[1:]:
            if pack_key(other) != pack_key(c):
                differ = [k for k in PACK_KEYS if getattr(other, k) != getattr(c, k)]
                raise MddpgError(
                    f"runs of one pack must share {', '.join(differ)}; train them in "
                    "separate packs."
                )
        self.configs = configs
        self.device = torch_device(c.device)
        if c.threads:
            torch.set_num_threads(c.threads)
        keep_freed_memory()  # no page faults on every update's fresh tensors
        # The env's own time limit: evaluation ignores a run's --max-episode-steps.
        eval_env, info = make_env(c.env)
        self.eval_envs = [eval_env] + [
            make_env(c.env)[0] for _ in range(max(x.eval_episodes for x in configs) - 1)
        ]
        self.agents = sum(x.agents for x in configs)
        self.population = Population(
            info.obs_dim,
            info.act_dim,
            self.agents,
            hidden=c.hidden,
            critic_layer_norm=c.critic_layer_norm,
            final_init=c.final_init,
            hyper=Hyper(c.gamma, c.tau, c.actor_lr, c.critic_lr),
            generator=None,  # each run draws its own distributor
            device=self.device,
            precision=PRECISIONS[c.precision],
            compiled=c.compile == "on",
        )
        # Compiled now, so the first update is timed like the others.
        self.compile_s = self.population.warm_up(c.batch_size) if c.compile == "on" else 0.0
        self.buffers = ReplayBuffers(
            [min(x.buffer_size, x.steps) for x in configs], info.obs_dim, info.act_dim, self.device
        )
        self.obs = np.zeros((self.agents, info.obs_dim), dtype=np.float32)  # [E, obs]
        self.loss_sums = torch.zeros(2, self.agents, device=self.device)  # critic, actor
        # Mini-batch rows for agents that compute but do not step (any stored rows do).
        self.no_batch = torch.zeros(
            self.agents, c.batch_size, dtype=torch.int64, device=self.device
        )
        self.runs: list[Run] = []
        first = 0
        for k, config in enumerate(configs):
            self.runs.append(Run(config, k, first, self))
            first += config.agents
        self.acting = ActingWeights(self.population, self.runs)
        self.stop_requested = False
        self.started = time.perf_counter()  # the session's clock (a resumed run adds its own)
        self.clock = Stopwatch()  # where the time goes
        self.sizes_met: Counter[int] = Counter()  # compiled: live-agent sizes met so far
        self.gather_after = GATHER_AFTER  # meetings before a compiled size is gathered

    def request_stop(self) -> None:
        """Every run finishes its current episode, saves a checkpoint and stops."""
        self.stop_requested = True

    def close(self) -> None:
        for run in self.runs:
            run.close()
        for env in self.eval_envs:
            env.close()

    # ---------------------------------------------------------------- the run
    def run(
        self,
        sinks: list[MetricsSink],
        progress: Callable[[int, Progress], None] | None = None,
    ) -> list[TrainResult]:
        """Train every run to its budget (or until stopped). A run that diverges ends
        `diverged` and the others go on. Raises `StopRequested` once every run that
        was training has stopped after `request_stop`."""
        self.begin(sinks, progress)
        while any(run.training for run in self.runs):
            self.step()
        self.clock.lap("other")
        if any(run.status == "interrupted" for run in self.runs):
            raise StopRequested(
                "stopped at env step " + ", ".join(str(run.env_steps) for run in self.runs)
            )
        return [run.result() for run in self.runs]

    def begin(
        self,
        sinks: list[MetricsSink],
        progress: Callable[[int, Progress], None] | None = None,
    ) -> None:
        """Give each run its sink and start its first episode (a run at its budget is
        finished); `step` then trains them."""
        for k, (run, sink) in enumerate(zip(self.runs, sinks, strict=True)):
            told = None if progress is None else functools.partial(progress, k)
            if run.begin(sink, told):
                self._start_episode(run)

    def step(self) -> None:
        """Lines 6-12 for every run at once, then the episode ends that are due."""
        acting = self._collect()
        if not acting:  # every run that was to act has just diverged
            return
        self._learn([a for a in acting if a.run.learns])
        self._end_episodes([a.run for a in acting])

    def _collect(self) -> list[Acting]:
        """Lines 6-10: every live agent of every training run acts `pi_i(s) (+ OU_i)`
        (one forward for the whole population), steps its env copy and stores its
        transition in its run's buffer; returns who acted."""
        clock = self.clock
        obs = torch.as_tensor(self.obs, device=self.device)
        mean_actions = self.population.act(self.acting.current(), obs).cpu().numpy()  # [E, act]
        acting, chosen = [], []
        for run in self.runs:
            if not run.training:
                continue
            idx = run.live()
            lo, hi = run.members.start, run.members.stop
            noisy: np.ndarray | None = self._guard(
                run, functools.partial(run.noisy, mean_actions[lo:hi])
            )
            if noisy is not None:
                acting.append(Acting(run, idx))
                chosen.append(noisy[idx])
        if not acting:
            return []
        members = np.concatenate([a.run.members.start + a.idx for a in acting])
        rings = np.concatenate([np.full(a.idx.size, a.run.ring) for a in acting])
        actions = np.concatenate(chosen)  # [L, act] in [-1, 1]
        clock.lap("act")

        next_obs = np.empty((members.size, self.obs.shape[1]), dtype=np.float32)
        rewards = np.empty(members.size)
        terminated = np.zeros(members.size, dtype=bool)
        ended = np.zeros(members.size, dtype=bool)
        at = 0
        for a in acting:
            for i in a.idx:
                o, r, term, trunc, _ = a.run.envs[i].step(a.run.info.to_env(actions[at]))
                next_obs[at], rewards[at], terminated[at], ended[at] = o, r, term, term or trunc
                at += 1
        clock.lap("env")

        self.buffers.add(rings, self.obs[members], actions, rewards, next_obs, terminated)
        self.obs[members] = next_obs
        at = 0
        for a in acting:
            step = slice(at, at + a.idx.size)
            a.run.count_step(a.idx, rewards[step], ended[step])
            at += a.idx.size
        clock.lap("buffer")
        return acting

    def _learn(self, learning: list[Acting]) -> None:
        """Lines 11-12: each agent that stepped (in a run whose buffer holds
        `learning_starts`) does one update on its own mini-batch, all in one call."""
        if not learning:
            return
        clock = self.clock
        batch_size = self.configs[0].batch_size
        idx_all = torch.cat(
            [self.buffers.indices(a.run.ring, a.idx.size, batch_size, a.run.generator)
             for a in learning]
        )  # fmt: skip
        updated = np.concatenate([a.run.members.start + a.idx for a in learning])
        live: Tensor | None = None
        gathered, passengers = False, 0
        if updated.size < self.agents:
            if self.population.compiled:
                # Compiled: gather the live agents into the next power of two (at least
                # 2) below the population, or, where the update runs in blocks, into
                # whole blocks, filled up with agents that compute and do not step; so a
                # pack compiles a few sizes, each once it is met often (GATHER_AFTER). A
                # compiled agent's bits are the same in any population of two or more,
                # gathered or not.
                block = self.population.block
                if block < self.agents:
                    size, graph = -(-updated.size // block) * block, block
                else:
                    size = graph = max(2, 1 << (updated.size - 1).bit_length())
                self.sizes_met[graph] += 1
                gathered = size < self.agents and self.sizes_met[graph] > self.gather_after
                if gathered and size > updated.size:
                    idle = np.setdiff1d(np.arange(self.agents), updated)[: size - updated.size]
                    passengers = idle.size
                    idx_all = torch.cat([idx_all, self.no_batch[:passengers]])
                    updated = np.concatenate([updated, idle])
            else:
                # Gather the live agents where few of them update. Compute every agent and
                # step only the live ones where that is cheaper (half or more live), and
                # for a single live agent: torch runs a batch of one matrix through other
                # kernels, so a lone agent would compute unlike in a batch.
                gathered = updated.size >= 2 and 2 * updated.size < self.agents
            live = torch.as_tensor(updated, device=self.device)
            if not gathered:
                idx_all = self.no_batch.index_copy(0, live, idx_all)
        batch = self.buffers.gather(idx_all)
        clock.lap("sample")
        losses = torch.stack(
            self.population.update(batch, live, gathered=gathered, passengers=passengers)
        )
        if passengers:
            assert live is not None
            live = live[:-passengers]
        if live is None:
            self.loss_sums += losses
        else:
            self.loss_sums.index_add_(1, live, losses)
        clock.lap("update")

    def _end_episodes(self, runs: list[Run]) -> None:
        """Line 13 for each run whose episode is over (then its next episode starts), the
        sigma adaptations that are due, and progress reports."""
        clock = self.clock
        for run in runs:
            if not run.training:
                continue
            self._guard(run, run.adapt_if_due)
            if not run.live().size:
                clock.lap("other")
                record = self._guard(
                    run, functools.partial(run.end_episode, self._take_loss_sums(run))
                )
                if record is not None:
                    run.after_episode(record)
                    if run.training:
                        self._start_episode(run)
                clock.lap("log")
            if run.agent_steps % 100 == 0 or not run.training:
                run.report()
        clock.lap("other")

    def _start_episode(self, run: Run) -> None:
        first = self._guard(run, run.start_episode)
        if first is not None:
            self.obs[run.members.start : run.members.stop] = first

    def _take_loss_sums(self, run: Run) -> tuple[float, float]:
        """The run's critic and actor losses summed over its episode's updates (reset)."""
        mine = slice(run.members.start, run.members.stop)
        critic, actor = self.loss_sums[:, mine].sum(1).tolist()
        self.loss_sums[:, mine] = 0.0
        return critic, actor

    def _guard(self, run: Run, step: Callable[[], Any]) -> Any:
        """Call `step`; a run that diverges ends `diverged`, the pack goes on without it."""
        try:
            return step()
        except DivergedError as exc:
            run.end("diverged", str(exc))
            return None

    def evaluate(self, actor: Tensor, seed: int, episodes: int) -> EvalEpisodes:
        """Deterministic episodes of the one-member `actor` on `episodes` eval envs, the
        k-th reset with `seed + k`; the episodes run side by side, one batched act per step.
        On a HalfCheetah body each episode's share of steps upside down is counted too."""
        envs = self.eval_envs[:episodes]
        obs = np.stack([env.reset(seed=seed + k)[0] for k, env in enumerate(envs)])
        obs = obs.astype(np.float32)
        info = self.runs[0].info
        returns = np.zeros(episodes)
        lengths = np.zeros(episodes, dtype=np.int64)
        probe = upside_down_probe(envs[0])
        flipped = np.zeros(episodes, dtype=np.int64)
        going = np.ones(episodes, dtype=bool)
        while going.any():
            idx = np.flatnonzero(going)
            with torch.no_grad():
                x = torch.as_tensor(obs[idx], device=self.device).unsqueeze(0)  # [1, L, obs]
                actions = self.population.actor_net(actor, x)[0].cpu().numpy()
            for j, k in enumerate(idx):
                o, r, term, trunc, _ = envs[k].step(info.to_env(actions[j]))
                obs[k] = o
                returns[k] += float(r)
                lengths[k] += 1
                if probe is not None:
                    flipped[k] += probe(envs[k].unwrapped)
                going[k] = not (term or trunc)
        shares = (flipped / lengths).tolist() if probe is not None else None
        return EvalEpisodes(returns.tolist(), lengths.tolist(), shares)
