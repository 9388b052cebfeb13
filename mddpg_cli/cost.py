"""What a grid costs before it runs: a small model of each pack's wall time.

A pack trains in loop steps. At each one every agent of a run that is not done takes
one env step (with its act, noise and storage), and the agents of the runs whose buffer
holds `learning_starts` do one batched update; evaluations add env steps of their own:

    seconds = step         x agent env steps
            + update       x batched updates
            + agent_update x agents in those updates
            + eval_step    x evaluation env steps

The four rates depend on the env and on the shapes of the pack (width, batch size,
LayerNorm, precision, device, threads) and the number of agents it batches. They are
measured from a couple of seconds of real training steps of a pack like the one
planned. Where the database holds finished packs of the same env and shapes, the rates
are scaled so that they price those packs at the time those packs took: the stored
runs know this machine's load and the evaluation episodes' real lengths. A pack then
takes `Work . Rates`; the packs of a grid go to the workers longest first.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import itertools
import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from mddpg_cli.config import TrainConfig

if TYPE_CHECKING:
    from mddpg_cli.trainer import Pack

# The settings a pack's speed depends on; two packs that share them share their rates.
# Compile is not among them: the stored packs scale the rates as a factor of this
# machine's speed, and each stored pack is priced at the rates of its own path.
COST_KEYS = ("env", "hidden", "batch_size", "critic_layer_norm", "precision", "device", "threads")
MEASURE_SECONDS = 2.0  # measured training per pack shape, at most


@dataclass(frozen=True)
class Member:
    """One run of a pack as the model sees it."""

    agents: int
    steps: int  # the budget in env steps
    done: int = 0  # env steps already done (an interrupted run that resumes)
    learning_starts: int = 1000
    eval_every: int = 0
    eval_episodes: int = 1
    eval_length: int = 1000  # steps of one evaluation episode: the env's time limit

    @property
    def loops(self) -> int:
        """Loop steps until the budget: each one takes `agents` env steps."""
        return math.ceil(max(self.steps - self.done, 0) / self.agents)

    @property
    def first_update(self) -> int:
        """The first loop step that updates: the buffer holds `learning_starts` after it."""
        return max(0, math.ceil((max(self.learning_starts, 1) - self.done) / self.agents) - 1)

    def evaluations(self, loops: int) -> int:
        """Evaluations in the first `loops` loop steps. A run evaluates at the first
        episode end at or after each `eval_every` mark (at most once per episode end;
        here every episode runs the env's full length), and at its budget, where the
        final evaluation stands for any mark due."""
        final = int(loops >= self.loops > 0)
        if not self.eval_every:
            return final
        episode = self.agents * self.eval_length  # env steps of one of the run's episodes

        def evaluating_ends(env_steps: int) -> int:  # before the budget, up to env_steps
            ends = min(env_steps, self.steps - 1) // episode
            return ends if episode >= self.eval_every else ends * episode // self.eval_every

        reached = min(self.steps, self.done + min(loops, self.loops) * self.agents)
        return evaluating_ends(reached) - evaluating_ends(self.done) + final


@dataclass(frozen=True)
class Work:
    """What a pack does: the quantities the rates multiply."""

    agent_steps: float
    updates: float
    agent_updates: float
    eval_steps: float

    def vector(self) -> np.ndarray:
        return np.array([self.agent_steps, self.updates, self.agent_updates, self.eval_steps])


@dataclass(frozen=True)
class Rates:
    """Seconds per unit of `Work`."""

    step: float
    update: float
    agent_update: float
    eval_step: float

    def vector(self) -> np.ndarray:
        return np.array([self.step, self.update, self.agent_update, self.eval_step])

    def seconds(self, work: Work) -> float:
        return float(work.vector() @ self.vector())


def member(config: TrainConfig, eval_length: int, done: int = 0) -> Member:
    return Member(
        agents=config.agents,
        steps=config.steps,
        done=done,
        learning_starts=config.learning_starts,
        eval_every=config.eval_every,
        eval_episodes=config.eval_episodes,
        eval_length=eval_length,
    )


def work(members: list[Member], loops: int | None = None) -> Work:
    """The work of a pack's first `loops` loop steps (None: all of them).

    The loop steps fall into stages between the steps where a run starts to update or
    reaches its budget; within a stage the same agents step and update."""
    end = max((m.loops for m in members), default=0)
    stop = end if loops is None else min(loops, end)
    marks = sorted({0, stop} | {min(b, stop) for m in members for b in (m.first_update, m.loops)})
    steps = updates = agent_updates = 0.0
    for lo, hi in itertools.pairwise(marks):
        learning = sum(m.agents for m in members if m.first_update <= lo < m.loops)
        steps += sum(  # the env steps they take (the budget may cut a loop step short)
            min(m.done + hi * m.agents, m.steps) - (m.done + lo * m.agents)
            for m in members
            if m.loops > lo
        )
        if learning:
            updates += hi - lo
            agent_updates += (hi - lo) * learning
    evals = sum(m.evaluations(stop) * m.eval_episodes * m.eval_length for m in members)
    return Work(steps, updates, agent_updates, float(evals))


def shape_key(config: TrainConfig) -> tuple[Any, ...]:
    return tuple(getattr(config, name) for name in COST_KEYS)


def eval_length(env_id: str) -> int:
    """Steps of one evaluation episode at most: the env's own time limit."""
    from mddpg_cli.envs import make_env

    env, info = make_env(env_id)
    env.close()
    return info.max_episode_steps or 1000


# ------------------------------------------------------------------ from the database
@dataclass(frozen=True)
class StoredPack:
    """A finished pack in a database: its runs' configs and the pack's wall time."""

    configs: list[TrainConfig]
    wall: float


def stored_packs(store: Any, config: TrainConfig) -> list[StoredPack]:
    """The database's finished packs of `config`'s env and shapes (a run trained alone
    is a pack of one); the wall time is the pack's last run's clock (a resumed run's
    clock adds its sessions)."""
    from mddpg_cli.config import stored_config

    by_pack: dict[str, list[Any]] = {}
    for row in store.runs():
        if row.env_id == config.env:
            by_pack.setdefault(row.pack or f"run-{row.id}", []).append(row)
    found = []
    for rows in by_pack.values():
        if any(r.status != "finished" or r.wall_s <= 0 for r in rows):
            continue
        try:
            configs = [stored_config(dict(r.config)) for r in rows]
        except Exception:  # settings this version no longer reads
            continue
        if all(shape_key(c) == shape_key(config) for c in configs):
            found.append(StoredPack(configs, max(r.wall_s for r in rows)))
    return found


# ------------------------------------------------------------------ measured
def _probe(c: TrainConfig) -> TrainConfig:
    """`c` as the measurement trains it: updating from its first step, never evaluating
    or checkpointing, with no budget of its own (the measurement ends its runs)."""
    return dataclasses.replace(
        c,
        steps=10**9,
        buffer_size=min(c.buffer_size, c.steps, 50_000),
        learning_starts=1,
        random_warmup=0,
        eval_every=0,
        eval_episodes=1,
        checkpoint_every=0,
        keep_checkpoint=False,
    )


def _timed_stage(pack: Pack, seconds: float) -> tuple[tuple[int, int, float, float], float]:
    """About `seconds` of the pack's loop steps (5 at least, after 3 untimed ones: first
    calls allocate, and compile a gathered size): (agent steps, loop steps, stepping s,
    updating s) and the env's share of the seconds."""
    for _ in range(3):
        pack.step()
    before = dict(pack.clock.totals)
    stepped = sum(r.env_steps for r in pack.runs)
    started, loops = time.perf_counter(), 0
    while loops < 5 or time.perf_counter() - started < seconds:
        pack.step()
        loops += 1
    spent = {n: t - before.get(n, 0.0) for n, t in pack.clock.totals.items()}
    updating = spent.get("sample", 0.0) + spent.get("update", 0.0)
    stepping = sum(spent.values()) - updating
    stepped = sum(r.env_steps for r in pack.runs) - stepped
    return (stepped, loops, stepping, updating), spent.get("env", 0.0)


def measure(configs: list[TrainConfig], seconds: float = MEASURE_SECONDS) -> Measured:
    """Rates from about `seconds` of real training steps of a pack like `configs`.

    Every run updates from its first step (learning_starts 1), and the runs are ended
    in the order their budgets end them, so each mix of stepping and updating agents
    the pack goes through is timed. The pack's own stopwatch splits each stage's time
    into stepping (act, env, storage, episode ends) and updating (sampling, update);
    the runs' counters say how many agents stepped (on a terminating env an agent
    whose episode is over waits for its run's others)."""
    from mddpg_cli.records import NullSink
    from mddpg_cli.trainer import Pack

    pack = Pack([_probe(c) for c in configs])
    # A compiled pack gathers its live agents once it has met their number 100 times,
    # which a training run soon has; the few loop steps timed here would not, and would
    # time every agent computed where the run computes the live ones: gather at once,
    # with every gathered size compiled first (a compile inside a timed stage would be
    # priced as training).
    if pack.population.compiled:
        pack.population.warm_up(configs[0].batch_size, gathered=True)
    pack.gather_after = 0
    loops_to_budget = [math.ceil(c.steps / c.agents) for c in configs]
    ends = sorted(set(loops_to_budget))
    stages: list[tuple[int, int, float, float]] = []  # agent steps, loops, step s, update s
    env_time = 0.0  # of the timed loop steps
    try:
        pack.begin([NullSink() for _ in configs])
        for k, end in enumerate(ends):
            share = seconds / 2 if k == 0 else seconds / 2 / max(len(ends) - 1, 1)
            stage, env_seconds = _timed_stage(pack, share)
            stages.append(stage)
            env_time += env_seconds
            for run, at in zip(pack.runs, loops_to_budget, strict=True):
                if at == end and run.training:
                    run.end("finished")
            if not any(r.training for r in pack.runs):
                break
        episodes = max(c.eval_episodes for c in configs)
        forward = _evaluation_forward(pack, episodes)
    finally:
        pack.close()
    agent_steps = sum(s[0] for s in stages)
    # The update line a + b * U through each stage's updating time per loop step, at
    # the stage's mean number of agents that stepped (and so updated) per loop step.
    points = [(s[0] / s[1], s[3] / s[1]) for s in stages]
    update, agent_update = _line(points)
    rates = Rates(
        step=sum(s[2] for s in stages) / agent_steps,
        update=update,
        agent_update=agent_update,
        # An evaluation env step: an env step, and its share of one run's actor forward
        # over the evaluation's episodes side by side.
        eval_step=env_time / agent_steps + forward / episodes,
    )
    return Measured(rates, min(p[0] for p in points), max(p[0] for p in points))


@dataclass(frozen=True)
class Measured:
    """Rates measured on a pack, good for packs of the same shapes whose agents lie in
    (or near) the range of agents the measured stages updated."""

    rates: Rates
    fewest: float
    most: float

    def covers(self, agents: int) -> bool:
        return 0.7 * self.fewest <= agents <= 1.3 * self.most


def _evaluation_forward(pack: Any, episodes: int, repeats: int = 50) -> float:
    """Seconds of the forward pass an evaluation does at each of its steps: one run's
    actor on its `episodes` observations (an evaluation's cost does not grow with the
    pack: each run evaluates alone)."""
    import torch

    actor = pack.runs[0].distributor()
    obs = torch.zeros(1, episodes, pack.obs.shape[1], device=pack.device)
    with torch.no_grad():
        for _ in range(3):
            pack.population.actor_net(actor, obs)
        started = time.perf_counter()
        for _ in range(repeats):
            pack.population.actor_net(actor, obs)
    return (time.perf_counter() - started) / repeats


# ------------------------------------------------------------------ kept rates
def rates_file() -> Path:
    """Where measured rates are kept: `rates.json` in MDDPG_CACHE_DIR (default
    ~/.cache/mddpg, beside the compile cache)."""
    return (
        Path(os.environ.get("MDDPG_CACHE_DIR") or Path.home() / ".cache" / "mddpg") / "rates.json"
    )


@functools.cache
def _cpuinfo() -> dict[str, str]:
    """The fields of /proc/cpuinfo (the last CPU's; empty where there is none)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        text = ""
    pairs = (line.split(":", 1) for line in text.splitlines() if ":" in line)
    return {key.strip(): value.strip() for key, value in pairs}


def cpu() -> str:
    """This CPU's model and widest vector units in words, e.g. "AMD EPYC (AVX2)"."""
    fields = _cpuinfo()
    flags = set(fields.get("flags", "").split())
    units = [name for flag, name in VECTOR_UNITS if flag in flags]
    model = fields.get("model name", "unknown CPU")
    return f"{model} ({', '.join(units) or 'no AVX'})"


VECTOR_UNITS = (
    ("avx2", "AVX2"),
    ("avx512f", "AVX-512"),
    ("avx512_bf16", "bf16"),
    ("amx_tile", "AMX"),
)


def machine() -> str:
    """This machine as the rates know it: its CPU model, vector units and cores, and the
    versions of torch and mddpg (either may change the speed)."""
    import torch

    from mddpg_cli import __version__

    fields = _cpuinfo()
    units = hashlib.sha256(fields.get("flags", "").encode()).hexdigest()[:12]
    model = fields.get("model name", "unknown CPU")
    return f"{model} [{units}] x{os.cpu_count()}, torch {torch.__version__}, mddpg {__version__}"


# Kept rates measured another way (a change to `measure`), or of code whose speed changed,
# are not reused: bump this (5: bf16 products in fp32 on CPUs without bf16 kernels).
MEASURE_VERSION = 5


def _rates_key(configs: list[TrainConfig]) -> str:
    """Rates hold for packs of these shapes, this update path, these methods and this many
    evaluation episodes (an evaluation step's forward is shared by its episodes)."""
    c = configs[0]
    methods = sorted({x.algo for x in configs})
    episodes = max(x.eval_episodes for x in configs)
    return json.dumps([MEASURE_VERSION, machine(), *shape_key(c), c.compile, methods, episodes])


def kept_rates(configs: list[TrainConfig]) -> Measured | None:
    """Rates measured earlier on this machine for a pack of these shapes and about this
    many agents, or None."""
    agents = sum(c.agents for c in configs)
    try:
        entries = json.loads(rates_file().read_text()).get(_rates_key(configs), [])
        entries = list(entries)
    except (OSError, ValueError, AttributeError, TypeError):  # none yet, or damaged
        return None
    for entry in entries:
        try:
            found = Measured(Rates(*entry["rates"]), entry["fewest"], entry["most"])
            covered = found.covers(agents)
        except (KeyError, TypeError, ValueError):  # a damaged entry: the others may hold
            continue
        if covered:
            return found
    return None


def keep_rates(configs: list[TrainConfig], measured: Measured) -> None:
    """Add `measured` to the kept rates (written whole, then renamed: another process
    reading the file never sees half of it). A cache that cannot be written is skipped."""
    path = rates_file()
    try:
        kept = json.loads(path.read_text()) if path.exists() else {}
    except (OSError, ValueError):
        kept = {}
    if not isinstance(kept, dict):
        kept = {}
    if not isinstance(kept.get(_rates_key(configs), []), list):
        kept.pop(_rates_key(configs))
    entry = {
        "rates": list(dataclasses.astuple(measured.rates)),
        "fewest": measured.fewest,
        "most": measured.most,
    }
    kept.setdefault(_rates_key(configs), []).append(entry)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_name(f"{path.name}.{os.getpid()}")
        partial.write_text(json.dumps(kept, indent=1) + "\n")
        os.replace(partial, path)
    except OSError:
        pass


def rates_of(
    configs: list[TrainConfig],
    seconds: float = MEASURE_SECONDS,
    measuring: Callable[[], None] | None = None,
) -> Measured:
    """The rates of a pack like `configs`: kept ones, or measured now (and kept), after
    calling `measuring`."""
    found = kept_rates(configs)
    if found is None:
        if measuring is not None:
            measuring()
        found = measure(configs, seconds)
        keep_rates(configs, found)
    return found


def _packing_probe(config: TrainConfig, runs: int) -> tuple[TrainConfig, list[TrainConfig]]:
    """One run of `config`'s shapes alone, and a pack of `runs` of them."""
    one = dataclasses.replace(config, algo="ddpg", agents=1)
    return one, [dataclasses.replace(one, seed=one.seed + k) for k in range(runs)]


def packing_known(config: TrainConfig, runs: int) -> float | None:
    """`packing_pays` from the rates kept on this machine, or None where either rate
    was never measured here (nothing is measured now)."""
    one, pack = _packing_probe(config, runs)
    alone, together = kept_rates([one]), kept_rates(pack)
    if alone is None or together is None:
        return None

    def per_agent_step(r: Rates, n: int) -> float:
        return r.step + r.update / n + r.agent_update

    return per_agent_step(alone.rates, 1) / per_agent_step(together.rates, len(pack))


def packing_pays(
    config: TrainConfig,
    runs: int,
    seconds: float = 1.0,
    say: Callable[[str], None] | None = None,
) -> float:
    """How much faster (> 1) or slower (< 1) `runs` one-agent runs of `config`'s shapes
    train as one pack than one process each: the seconds of an agent's env step with
    its update, alone against in a pack of `runs`, at rates measured on this machine
    (kept, so a machine measures each shape once; `say` hears when it measures)."""
    one, pack = _packing_probe(config, runs)
    said = False

    def measuring() -> None:
        nonlocal said
        if say is not None and not said:
            said = True
            say(
                f"measuring whether {config.hidden}-wide {config.env} runs train faster "
                "packed on this machine (once: the rates are kept)..."
            )

    def per_agent_step(configs: list[TrainConfig]) -> float:
        r = rates_of(configs, seconds, measuring).rates
        return r.step + r.update / len(configs) + r.agent_update

    return per_agent_step([one]) / per_agent_step(pack)


def _line(points: list[tuple[float, float]]) -> tuple[float, float]:
    """Intercept and slope of y = a + b x (both >= 0) through `points`: flat where the
    slope comes out negative, through the origin where the points have one x or the
    intercept comes out negative."""
    xs = np.array([p[0] for p in points])
    ys = np.array([p[1] for p in points])
    if np.ptp(xs) > 0:
        b, a = np.polyfit(xs, ys, 1)
        if a >= 0 and b >= 0:
            return float(a), float(b)
        if b < 0:  # no cost per agent to be seen (a compiled pack computes them all)
            return float(ys.mean()), 0.0
    return 0.0, float((xs @ ys) / (xs @ xs))


# ------------------------------------------------------------------ the plan
@dataclass(frozen=True)
class Estimate:
    packs: list[float]  # seconds of each pack
    seconds: float  # the grid on its workers, longest pack first
    sources: dict[str, str]  # per env, where its rates came from


def estimate(
    packs: list[list[TrainConfig]],
    workers: int,
    stores: list[Any] | None = None,
    done: list[list[int]] | None = None,
    seconds: float = MEASURE_SECONDS,
) -> Estimate:
    """Each pack's seconds and the grid's. The rates are measured for `seconds` per pack
    shape (env, shapes, compiled or not, and about the number of agents); where
    `stores` hold finished packs of the same env and shapes, the rates are scaled by
    this machine's factor: the stored packs' wall times over their price at the rates
    of their own path (measured the same way)."""
    lengths: dict[str, int] = {}
    measured: dict[str, list[Measured]] = {}
    scales: dict[tuple[Any, ...], tuple[float, int]] = {}
    sources: dict[str, str] = {}
    fresh: set[str] = set()  # envs with rates measured now (the others: kept ones)
    times = [0.0] * len(packs)

    def length(env: str) -> int:
        if env not in lengths:
            lengths[env] = eval_length(env)
        return lengths[env]

    def rates_for(configs: list[TrainConfig]) -> Rates:
        # Rates hold for a pack of their own mix of methods (and evaluation episodes), as
        # the kept ones: a stored pack priced at the rates of a planned pack of another
        # mix (one method edited) would scale the estimate by that mix's cost instead.
        key = _rates_key(configs)
        agents = sum(c.agents for c in configs)
        known = [m for m in measured.setdefault(key, []) if m.covers(agents)]
        if not known:
            known = [rates_of(configs, seconds, lambda: fresh.add(configs[0].env))]
            measured[key] += known
        return known[0].rates

    def priced(configs: list[TrainConfig], rates: Rates, done: list[int] | None = None) -> float:
        n = length(configs[0].env)
        return rates.seconds(
            work([member(c, n, done[j] if done else 0) for j, c in enumerate(configs)])
        )

    # The biggest packs first: their stages cover the smaller ones of the same shapes.
    for k in sorted(range(len(packs)), key=lambda k: -sum(c.agents for c in packs[k])):
        configs = packs[k]
        c, rates = configs[0], rates_for(configs)
        key = shape_key(c)
        if key not in scales:
            stored = [p for store in stores or [] for p in stored_packs(store, c)]
            walls = sum(p.wall for p in stored)
            price = sum(priced(p.configs, rates_for(p.configs)) for p in stored)
            scales[key] = (walls / price, len(stored)) if stored and price > 0 else (1.0, 0)
        scale, count = scales[key]
        measured_how = (
            f"rates measured over {seconds:g} s of training per pack shape"
            if c.env in fresh
            else f"rates measured earlier on this machine (kept in {rates_file()})"
        )
        sources[c.env] = measured_how + (
            f", scaled by {scale:.2f} to {count} finished pack(s) of its shapes in the database"
            if count
            else ""
        )
        times[k] = scale * priced(configs, rates, done[k] if done else None)
    return Estimate(times, schedule(times, workers), sources)


def schedule(times: list[float], workers: int) -> float:
    """The wall time of packs on `workers` processes, each next pack (longest first) to
    the worker that frees first."""
    loads = [0.0] * max(1, min(workers, len(times)))
    for t in sorted(times, reverse=True):
        loads[loads.index(min(loads))] += t
    return max(loads)


def progress_text(done: int, total: int, seconds: float) -> str:
    """`done of total env steps (pct), rate, time left at that rate` of a progress line:
    the rate is since the start, `seconds` ago."""
    rate = done / max(seconds, 1e-9)
    text = (
        f"{done:,} of {total:,} env steps ({100 * done / max(total, 1):.0f}%), "
        f"{rate:,.0f} env steps/s"
    )
    return text + (f", {duration(max(0, total - done) / rate)} left" if rate > 0 else "")


def duration(seconds: float) -> str:
    """A time as a person plans by it: minutes, or hours said plainly when it is hours."""
    if seconds < 60:
        return "under a minute"
    if seconds < 90 * 60:
        return f"about {seconds / 60:.0f} min"
    hours = seconds / 3600
    return f"about {hours:.1f} hours" + (" (several hours)" if hours >= 2 else "")
