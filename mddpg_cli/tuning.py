"""`mddpg study tune`: the study's settings tuned on its tuning seeds only, with Optuna.

Per env and method one Optuna study: the grid sampler walks every combination of the
choices, TPE samples ranges. A trial is one pack: the method at the trial's settings
on every tuning seed, at a fraction of the env's budget, into the tuning database
(group `tune-ENV-METHOD-SETTINGS`, so a trial already trained is read, not trained
again). Its score is the mean over seeds of each run's last-quarter mean evaluation
return (or final evaluation). With `prune = true`, a median pruner reads each trial's
evaluation curve (mean over its seeds) while it trains and stops a trial below the
median of the others at the same step; its runs are marked `pruned`.

Optuna's storage is a database of its own beside the tuning runs (`NAME.optuna.db`):
Optuna keeps its own tables and its own alembic_version. After Ctrl-C or kill -9 the
same command resumes: trials left running are taken up again, their runs resumed
from their checkpoints.

The choice: shared settings (tuned for every method together) take the value with the
best sum over methods of each method's best trial at it; then each method takes its
best trial at that value. It is written to the tuning's `out` file, which `study run`
applies.
"""

from __future__ import annotations

import itertools
import json
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from mddpg_cli.grid import Pool, matches, plan, raise_interrupt, warm_workers
from mddpg_cli.study import jobs_for
from mddpg_cli.study_file import Param, Study, short

POLL_S = 1.0


@dataclass
class TrialResult:
    env: str
    method: str
    values: dict[str, Any]
    group: str
    state: str  # complete, pruned or failed
    score: float | None


def trial_group(env: str, method: str, values: dict[str, Any]) -> str:
    tag = "-".join(f"{k}{v}" for k, v in values.items())
    return f"tune-{short(env)}-{method}" + (f"-{tag}" if tag else "")


def optuna_storage_url(study: Study) -> str:
    assert study.tune is not None
    path = study.tune.db.with_suffix(".optuna.db")
    return f"sqlite:///{path.resolve()}"


def _grid_sampler(space: dict[str, list[Any]]) -> Any:
    """Optuna's grid sampler, without its call to `Study.stop` when the grid is done: that
    works inside `Study.optimize` only, and here trials are asked for and told (the number
    of trials left is counted from the grid's size instead)."""
    import optuna

    class Grid(optuna.samplers.GridSampler):
        def after_trial(self, *args: Any, **kwargs: Any) -> None:
            pass

    return Grid(space, seed=0)


def _optuna_choices(param: Param) -> list[Any]:
    """A parameter's choices as Optuna sees them (a bundle's: its indices)."""
    return list(range(len(param.choices))) if param.bundle else list(param.choices)


def settings_of(params: tuple[Param, ...], chosen: dict[str, Any]) -> dict[str, Any]:
    """The settings of a trial's Optuna parameters (a bundle expands into its table)."""
    values: dict[str, Any] = {}
    for p in params:
        values.update(p.expand(chosen[p.name]))
    return values


def _suggest(trial: Any, param: Param, field_type: Any) -> Any:
    if not param.is_range:
        return trial.suggest_categorical(param.name, _optuna_choices(param))
    assert param.low is not None and param.high is not None
    if field_type is int:
        return trial.suggest_int(param.name, int(param.low), int(param.high), log=param.log)
    return trial.suggest_float(param.name, param.low, param.high, log=param.log)


def _score(values: list[float], kind: str) -> float:
    from mddpg_cli.scores import last_quarter_mean

    y = np.asarray(values, float)
    return float(y[-1]) if kind == "final" else last_quarter_mean(y)


def _curves(store: Any, run_ids: list[int]) -> list[list[tuple[int, float]]]:
    return [[(e.env_steps, e.mean_return) for e in store.evaluations(r)] for r in run_ids]


def trial_score(store: Any, run_ids: list[int], kind: str) -> float:
    """Mean over the trial's runs of each run's score (last-quarter mean or final eval)."""
    curves = _curves(store, run_ids)
    return float(np.mean([_score([y for _, y in c], kind) for c in curves]))


class _Running:
    """One trial's pack training in a worker process."""

    def __init__(
        self,
        opt: Any,
        trial: Any,
        result: TrialResult,
        jobs: list[Any],
        pool: Pool,
        db: str,
        reported: int,
        store: Any,
    ) -> None:
        from mddpg_cli.store import RunFilter

        self.opt, self.trial, self.result, self.jobs = opt, trial, result, jobs
        self.reported = reported  # evaluations reported to the pruner (before a restart too)
        self.resumed = [j.resume_id for j in jobs if j.resume_id is not None]
        self.start = sum(  # the env steps its resumed runs start from: their checkpoints
            store.get_run(i).checkpoint_env_steps or 0 for i in self.resumed
        )
        self.before = {r.id for r in store.runs(RunFilter(group=result.group))} - set(
            self.resumed
        )  # the group's runs before it started (kept seeds)
        self.steps = sum(job.config.steps for job in jobs) - self.start  # to train
        self.worker = pool.start(jobs, db, result.group)


PROGRESS_EVERY_S = 60.0  # a progress line at least this often while trials train


class _Progress:
    """`study tune`'s progress: trials ended of those to run, env steps trained of those
    planned (a trial read from the database or pruned plans less), the rate since the
    start and the time left at that rate."""

    def __init__(self, trials: int, steps: int) -> None:
        self.trials, self.steps = trials, steps
        self.ended = 0
        self.trained = 0  # env steps trained by trials that ended
        self.t0 = self.said = time.monotonic()

    def started(self, planned: int, running: _Running | None) -> None:
        """A trial of `planned` env steps started (`running`), or was read (None)."""
        self.steps += (running.steps if running is not None else 0) - planned
        self.ended += running is None

    def finished(self, job: _Running, store: Any) -> None:
        trained = _trained(job, store)
        self.trained += trained
        self.steps -= job.steps - trained  # a pruned or failed trial trains no more
        self.ended += 1

    def line(self, running: list[_Running], store: Any) -> str | None:
        """The progress line, once per PROGRESS_EVERY_S (else None)."""
        from mddpg_cli.cost import progress_text

        now = time.monotonic()
        if now - self.said < PROGRESS_EVERY_S:
            return None
        self.said = now
        done = self.trained + sum(_trained(job, store) for job in running)
        return (
            f"{time.strftime('%H:%M:%S')} tuning: {self.ended} of {self.trials} trial(s) "
            f"ended, {len(running)} training, {progress_text(done, self.steps, now - self.t0)}"
        )


def _trained(job: _Running, store: Any) -> int:
    """The env steps a trial's runs have trained since it started: its resumed runs and
    the runs its group gained."""
    from mddpg_cli.store import RunFilter

    runs = {r.id: r for r in store.runs(RunFilter(group=job.result.group))}
    mine = [r for i, r in runs.items() if i not in job.before]
    mine += [store.get_run(i) for i in job.resumed if i not in runs]
    return max(0, sum(r.env_steps for r in mine) - job.start)


def _twins(training: list[Any], planned: list[Any]) -> bool:
    """Whether a cell of `planned` has the settings of one `training` (another method's
    trial can: its run would be read, once that trial has trained it)."""
    wanted = {job.seed: job.config.to_dict() for job in planned}
    return any(
        job.seed in wanted and matches(job.config.to_dict(), wanted[job.seed]) for job in training
    )


def trial_jobs(study: Study, env: str, method: str, values: dict[str, Any]) -> list[Any]:
    """A trial's cells: the method at `values` (over the study file's settings) on every
    tuning seed, at the tuning budget, evaluated `evaluations` times."""
    tuning = study.tune
    assert tuning is not None
    steps = tuning.steps(study.envs[env].steps)
    extra = {"eval_every": max(1, steps // tuning.evaluations)}
    return jobs_for(study, env, [method], tuning.seeds, {}, steps=steps, extra=extra,
                    trial=values)  # fmt: skip


def tune(
    study: Study,
    envs: list[str],
    *,
    parallel: int,
    say: Callable[[str], None],
    price: Callable[[list[list[Any]], Any], str] | None = None,
) -> list[TrialResult]:
    """Run (or resume) every env's tuning; returns every trial's result. `price`: the
    time-estimate line of packs, given the tuning's store (said before the first trial
    starts)."""
    import optuna

    warm_workers(compiler=True)  # tuning budgets are long enough to compile, mostly

    from mddpg_cli.store import Store

    assert study.tune is not None
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study.tune.db.parent.mkdir(parents=True, exist_ok=True)
    store = Store(str(study.tune.db))
    store.mark_gone_runs()
    tuner = _Tuner(study, store, say, Pool(parallel))
    storage = optuna.storages.RDBStorage(optuna_storage_url(study))
    for env in envs:
        for method in study.methods:
            if study.tune.params(env, method):  # else the method keeps the file's settings
                tuner.load(env, method, storage)
    tuner.announce(price)
    previous = signal.signal(signal.SIGTERM, raise_interrupt)  # `kill` stops it like Ctrl-C
    try:
        tuner.run()
    except KeyboardInterrupt:
        tuner.stop()
        raise
    finally:
        signal.signal(signal.SIGTERM, previous)
    return tuner.results


Waiting = tuple[str, str, Any, Any, int]  # env, method, Optuna study, trial, reports made


class _Tuner:
    """One `study tune`: each env and method's Optuna study and the trials it has left,
    the trials training (one pack each, in a worker process), and every trial's result."""

    def __init__(self, study: Study, store: Any, say: Callable[[str], None], pool: Pool) -> None:
        from mddpg_cli.database import database_url

        assert study.tune is not None
        self.study, self.tuning, self.store, self.say = study, study.tune, store, say
        self.url = database_url(str(study.tune.db))
        self.results: list[TrialResult] = []
        self.sources: list[tuple[str, str, Any, int]] = []  # env, method, study, trials left
        self.resumed: list[Waiting] = []  # trials left running by an earlier tuning
        self.pool = pool  # the workers of the trials training
        self.running: list[_Running] = []
        self.deferred: list[Waiting] = []  # trials whose twin is training
        self.progress = _Progress(0, 0)

    def load(self, env: str, method: str, storage: Any) -> None:
        """The env and method's Optuna study: its done trials' results, its trials left
        running (resumed first), and how many trials it has still to ask for."""
        import optuna

        tuning = self.tuning
        params = tuning.params(env, method)
        opt = optuna.create_study(
            study_name=f"{self.study.name}-{short(env)}-{method}", storage=storage,
            sampler=self._sampler(params), pruner=self._pruner(env), direction="maximize",
            load_if_exists=True,
        )  # fmt: skip
        taken = []  # the Optuna values of trials that are done or still running
        current = {p.name for p in params}
        state = optuna.trial.TrialState
        for frozen in opt.get_trials(deepcopy=False):
            if frozen.params and set(frozen.params) != current:
                continue  # a trial of an earlier space: its runs are read by settings
            if frozen.state == state.RUNNING:
                trial = optuna.trial.Trial(opt, frozen._trial_id)
                self.resumed.append((env, method, opt, trial, len(frozen.intermediate_values)))
                taken.append(dict(frozen.params))
            elif frozen.state in (state.COMPLETE, state.PRUNED):
                values = settings_of(params, dict(frozen.params))
                group = trial_group(env, method, values)
                word = frozen.state.name.lower()
                self.results.append(TrialResult(env, method, values, group, word, frozen.value))
                taken.append(dict(frozen.params))
            elif frozen.state == state.WAITING:  # enqueued, not asked
                taken.append(dict(frozen.system_attrs.get("fixed_params", {})))
                self.sources.append((env, method, opt, 1))
        if tuning.sampler == "grid":  # every combination not taken yet, failed ones again
            names = [p.name for p in params]
            for combo in itertools.product(*(_optuna_choices(p) for p in params)):
                chosen = dict(zip(names, combo, strict=True))
                if chosen not in taken:
                    opt.enqueue_trial(chosen)
                    self.sources.append((env, method, opt, 1))
        else:
            self.sources.append((env, method, opt, max(0, tuning.trials - len(taken))))

    def _sampler(self, params: tuple[Param, ...]) -> Any:
        import optuna

        if self.tuning.sampler == "grid":
            return _grid_sampler({p.name: _optuna_choices(p) for p in params})
        return optuna.samplers.TPESampler(seed=0)

    def _pruner(self, env: str) -> Any:
        import optuna

        if not self.tuning.prune:
            return optuna.pruners.NopPruner()
        steps = self.tuning.steps(self.study.envs[env].steps)
        return optuna.pruners.MedianPruner(n_startup_trials=2, n_warmup_steps=steps // 4)

    def planned(self, env: str, method: str) -> int:
        """A fresh trial's env steps: every tuning seed at the tuning budget."""
        return len(self.tuning.seeds) * self.tuning.steps(self.study.envs[env].steps)

    def announce(self, price: Callable[[list[list[Any]], Any], str] | None) -> None:
        """Say what the tuning will cost (with `price`) and set up its progress lines."""
        fresh = [(env, method) for env, method, _, left in self.sources for _ in range(left)]
        if price is not None and (fresh or self.resumed):
            packs = [trial_jobs(self.study, env, method, {}) for env, method in fresh]
            for env, method, _, trial, _ in self.resumed:
                values = settings_of(self.tuning.params(env, method), dict(trial.params))
                packs.append(
                    plan(self.store, None, trial_jobs(self.study, env, method, values)).todo
                )
            self.say(price([pack for pack in packs if pack], self.store))
        every = fresh + [(env, method) for env, method, *_ in self.resumed]
        self.progress = _Progress(len(every), sum(self.planned(e, m) for e, m in every))

    def run(self) -> None:
        """Start trials while the pool has room, poll them, until none is left."""
        queue = list(self.resumed)
        while True:
            while not self.pool.full:
                waiting = queue.pop(0) if queue else self._ask()
                if waiting is None:
                    break
                started = self.start(*waiting)
                if started is not None:
                    self.running.append(started)
            if not self.running:
                return
            time.sleep(POLL_S)
            for job in list(self.running):
                if _poll(job, self.store, self.tuning, self.say):
                    self.running.remove(job)
                    self.progress.finished(job, self.store)
                    self.results.append(job.result)
                    queue += self.deferred  # a twin of a trial that ended is read, not trained
                    self.deferred.clear()
            self.pool.ended()  # the trials' own polls have read their exit codes
            line = self.progress.line(self.running, self.store)
            if line is not None:
                self.say(line)

    def _ask(self) -> Waiting | None:
        """A new trial of the first study with trials left, or None."""
        for k, (env, method, opt, left) in enumerate(self.sources):
            if left > 0:
                self.sources[k] = (env, method, opt, left - 1)
                return env, method, opt, opt.ask(), 0
        return None

    def start(self, env: str, method: str, opt: Any, trial: Any, reported: int) -> _Running | None:
        """The trial in a worker (None: read from the database, or waiting for its twin)."""
        from mddpg_cli.config import field_type

        params = self.tuning.params(env, method)
        raw = {p.name: _suggest(trial, p, None if p.bundle else field_type(p.name)) for p in params}
        values = settings_of(params, raw)
        group = trial_group(env, method, values)
        jobs = trial_jobs(self.study, env, method, values)
        if any(job.result.group == group or _twins(job.jobs, jobs) for job in self.running):
            self.deferred.append((env, method, opt, trial, reported))  # the same settings
            return None
        laid = plan(self.store, None, jobs)  # a run with the trial's settings, in any group
        result = TrialResult(env, method, values, group, "complete", None)
        if not laid.todo:  # every seed of the trial is in the database already
            self._read(opt, trial, result, [run for _, run in laid.kept])
            self.progress.started(self.planned(env, method), None)
            return None
        job = _Running(opt, trial, result, laid.todo, self.pool, self.url, reported, self.store)
        self.progress.started(self.planned(env, method), job)
        self.say(f"trial {group}: {self._start_line(env, job, len(laid.todo))}")
        return job

    def _read(self, opt: Any, trial: Any, result: TrialResult, runs: list[Any]) -> None:
        """A trial whose runs are all stored: told to Optuna as they ended."""
        import optuna

        if any(r.status == "pruned" for r in runs):
            opt.tell(trial, state=optuna.trial.TrialState.PRUNED)
            result.state = "pruned"
        elif any(r.status != "finished" for r in runs):
            opt.tell(trial, state=optuna.trial.TrialState.FAIL)
            result.state = "failed"
        else:
            result.score = trial_score(self.store, [r.id for r in runs], self.tuning.score)
            opt.tell(trial, result.score)
        self.results.append(result)
        self.say(f"trial {result.group}: {result.state}, read from {self.tuning.db.name}")

    def _start_line(self, env: str, job: _Running, todo: int) -> str:
        steps, new = self.tuning.steps(self.study.envs[env].steps), todo - len(job.resumed)
        if not job.resumed:
            return f"training {new} run(s) at {steps:,} env steps"
        at = sorted({self.store.get_run(i).checkpoint_env_steps or 0 for i in job.resumed})
        line = (
            f"resuming {len(job.resumed)} run(s) from {'/'.join(f'{n:,}' for n in at)} "
            f"of {steps:,} env steps"
        )
        return line + (f", training {new} new" if new else "")

    def stop(self) -> None:
        """Ctrl-C or kill: each training trial's runs save a checkpoint and end."""
        self.pool.stop()
        self.store.mark_gone_runs()


def _poll(job: _Running, store: Any, tuning: Any, say: Callable[[str], None]) -> bool:
    """Report the trial's new evaluations to the pruner; stop it if pruned. True when the
    trial has ended (complete, pruned or failed)."""
    import optuna

    from mddpg_cli.store import RunFilter

    opt = job.opt
    runs = store.runs(RunFilter(group=job.result.group))
    ids = [r.id for r in runs if r.seed in tuning.seeds]
    curves = _curves(store, ids)
    common = min((len(c) for c in curves), default=0) if len(curves) == len(tuning.seeds) else 0
    for k in range(job.reported, common):
        step = curves[0][k][0]
        job.trial.report(float(np.mean([c[k][1] for c in curves])), step)
        job.reported = k + 1
        if job.worker.alive and job.trial.should_prune():
            job.worker.stop()
            job.worker.wait()
            for run in store.runs(RunFilter(group=job.result.group)):
                if run.status in ("interrupted", "running"):
                    store.finish_run(
                        run.id, "pruned", f"pruned by the median pruner at {step:,} env steps"
                    )
                    store.remove_checkpoint(run.id)
            opt.tell(job.trial, state=optuna.trial.TrialState.PRUNED)
            job.result.state = "pruned"
            say(f"trial {job.result.group}: pruned at {step:,} env steps")
            return True
    if job.worker.alive:
        return False
    code = job.worker.wait()
    runs = store.runs(RunFilter(group=job.result.group))
    finished = [r for r in runs if r.status == "finished"]
    if code != 0 or len(finished) < len(tuning.seeds):
        opt.tell(job.trial, state=optuna.trial.TrialState.FAIL)
        job.result.state = "failed"
        ended = ", ".join(f"run {r.id} {r.status}" for r in runs) or "no runs"
        say(f"trial {job.result.group}: failed ({ended}; worker exit code {code})")
        return True
    job.result.score = trial_score(store, [r.id for r in finished], tuning.score)
    opt.tell(job.trial, job.result.score)
    say(f"trial {job.result.group}: {job.result.score:,.1f}")
    return True


def choose(study: Study, results: list[TrialResult]) -> dict[str, dict[str, dict[str, Any]]]:
    """Per env: the shared settings with the best sum over methods of each method's best
    trial at them, then each method's best trial at those (complete trials only)."""
    assert study.tune is not None
    chosen: dict[str, dict[str, dict[str, Any]]] = {}
    for env in dict.fromkeys(r.env for r in results):
        shared_keys = [p.name for p in study.tune.shared.get(env, ())]
        done = [
            r for r in results if r.env == env and r.state == "complete" and r.score is not None
        ]

        def shared_of(r: TrialResult, keys: list[str] = shared_keys) -> tuple[Any, ...]:
            return tuple(r.values[k] for k in keys)

        methods = list(dict.fromkeys(r.method for r in done))
        candidates = [
            v for v in dict.fromkeys(shared_of(r) for r in done)
            if all(any(r.method == m and shared_of(r) == v for r in done) for m in methods)
        ]  # fmt: skip
        if not candidates:
            continue
        best_shared = max(
            candidates,
            key=lambda v: sum(
                max(_value(r) for r in done if r.method == m and shared_of(r) == v) for m in methods
            ),
        )
        entry: dict[str, dict[str, Any]] = {}
        if shared_keys:
            entry["shared"] = dict(zip(shared_keys, best_shared, strict=True))
        for m in methods:
            mine = [r for r in done if r.method == m and shared_of(r) == best_shared]
            best = max(mine, key=_value)
            own = {k: v for k, v in best.values.items() if k not in shared_keys}
            if own:
                entry[m] = own
        chosen[env] = entry
    return chosen


def is_chosen(chosen: dict[str, dict[str, dict[str, Any]]], result: TrialResult) -> bool:
    """Whether `result`'s settings are the ones chosen for its env and method."""
    parts = chosen.get(result.env, {})
    wanted = {**parts.get("shared", {}), **parts.get(result.method, {})}
    return result.state == "complete" and wanted == result.values


def _value(result: TrialResult) -> float:
    return result.score if result.score is not None else -float("inf")


def write_tuned(study: Study, chosen: dict[str, dict[str, dict[str, Any]]]) -> None:
    """The chosen settings as TOML, one table per env and part ("shared" or a method),
    in the study file's order. A file that already says the same is left as it is (a
    shipped file stays byte for byte, whatever its comments)."""
    import tomllib

    assert study.tune is not None
    out = study.tune.out

    def rank(items: list[str]) -> Callable[[str], int]:  # the study's order; others last
        return lambda item: items.index(item) if item in items else len(items)

    envs, parts_order = list(study.envs), ["shared", *study.methods]
    tables = {
        env: {part: chosen[env][part] for part in sorted(chosen[env], key=rank(parts_order))}
        for env in sorted(chosen, key=rank(envs))
    }
    kept = {env: {p: v for p, v in parts.items() if v} for env, parts in tables.items()}
    wanted = {env: parts for env, parts in kept.items() if parts}
    if out.exists():
        try:
            if tomllib.loads(out.read_text()) == wanted:
                return
        except tomllib.TOMLDecodeError:
            pass  # written again below
    lines = [
        f"# Written by `mddpg study tune {study.path.name}`: the tuned settings that",
        "# `mddpg study run` applies (per env: shared by every method, then each method's).",
        "",
    ]
    for env, parts in wanted.items():
        for part, values in parts.items():
            lines.append(f'["{env}"."{part}"]')
            lines += [f"{k} = {json.dumps(v)}" for k, v in values.items()]
            lines.append("")
    out.write_text("\n".join(lines))
