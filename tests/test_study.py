"""`mddpg study tune | run | report`: a study file tuned, run and reported by the package."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import re
import signal
import sqlite3
import subprocess
import sys
import time
import tomllib
from pathlib import Path
from typing import Any

import imageio.v3 as iio
import pytest
from typer.testing import CliRunner, Result

from mddpg_cli import study as studies
from mddpg_cli import tuning, verdicts
from mddpg_cli.cli import app
from mddpg_cli.commands import grid_run
from mddpg_cli.config import TrainConfig

runner = CliRunner()
PAPER = Path(__file__).resolve().parents[1] / "experiments" / "paper"

# Two envs, two methods, three seeds, a two-choice tuning: seconds per run.
SMALL = """
name = "small"
seeds = 3
db = "{env}.db"
group = "small-{env}"

[settings]
hidden = 16
batch_size = 32
learning_starts = 100
eval_episodes = 1
checkpoint_every = 200

[env."Pendulum-v1"]
steps = 600
eval_every = 200

[env."InvertedPendulum-v5"]
steps = 600
eval_every = 200

[methods]
ddpg = { algo = "ddpg" }
multi-n2 = { algo = "multi", agents = 2 }

[compare]
challenger = "multi-n2"

[tune]
seeds = [100, 101, 102]
budget = "1/2"
evaluations = 3

[tune.space.ddpg]
ou_dt = [0.01, 1.0]

[tune.space.multi-n2]
ou_dt = [0.01, 1.0]
"""


def _write(folder: Path, text: str = SMALL) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "study.toml"
    path.write_text(text)
    return path


def _query(db: Path, sql: str, *args: object) -> list[tuple[Any, ...]]:
    """Rows of `sql` on `db`, the connection closed at once: a connection left open in
    this process would share SQLite's file locks with the commands the test invokes."""
    with contextlib.closing(sqlite3.connect(db)) as con:
        return con.execute(sql, args).fetchall()


def _invoke(*args: str) -> Result:
    result = runner.invoke(app, list(args))
    assert result.exit_code == 0, result.output
    return result


@pytest.mark.slow
def test_a_small_study_is_tuned_run_and_reported_from_its_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # a progress line at every poll instead of every minute (stderr is not a terminal)
    monkeypatch.setattr(tuning, "PROGRESS_EVERY_S", 0.0)
    monkeypatch.setattr(grid_run, "PROGRESS_EVERY_S", 0.0)
    path = _write(tmp_path)
    tuned = _invoke("study", "tune", str(path))
    said = " ".join(tuned.stderr.split())  # the console wraps at 80 columns
    assert "estimate: " in said and " for 8 trial(s), " in said, said
    ended = [int(n) for n in re.findall(r"tuning: (\d+) of 8 trial\(s\) ended, ", said)]
    assert len(ended) > 1 and ended == sorted(ended), said  # lines as it goes, only forward
    assert "tuning: 8 of 8 trial(s) ended, 0 training, 7,200 of 7,200 env steps (100%)" in said
    # every trial in the table, one chosen per env and method
    table = [
        line for line in tuned.stdout.splitlines() if line.startswith("| ") and "ou_dt" in line
    ]
    assert len(table) == 8 and sum("(chosen)" in line for line in table) == 4
    chosen = tomllib.loads((tmp_path / "study-tuned.toml").read_text())
    assert set(chosen) == {"Pendulum-v1", "InvertedPendulum-v5"}
    assert all(
        chosen[env][m]["ou_dt"] in (0.01, 1.0) for env in chosen for m in ("ddpg", "multi-n2")
    )
    seeds = {s for (s,) in _query(tmp_path / "study-tuning.db", "select distinct seed from runs")}
    budgets = {b for (b,) in _query(tmp_path / "study-tuning.db", "select budget from runs")}
    assert seeds == {100, 101, 102} and budgets == {300}  # held-out seeds, half the budget
    assert (tmp_path / "study-tuning.optuna.db").exists()  # Optuna's tables beside, not in

    ran = _invoke("study", "run", str(path))
    # each env's estimate is scaled to the finished trials of its shapes in the tuning db
    said = " ".join(ran.stderr.split())
    assert said.count("finished pack(s) of its shapes in the database") == 2, said
    # off a terminal: a line per run that ends, named by its study method, and progress
    for env in ("Pendulum-v1", "InvertedPendulum-v5"):
        for method in ("ddpg", "multi-n2"):
            for seed in (0, 1, 2):
                assert f"({env} {method} seed {seed}) finished at 600 env steps" in said
    for short in ("pendulum", "inverted_pendulum"):
        assert f"small-{short}: 6 of 6 run(s) ended, 3,600 of 3,600 env steps (100%)" in said
    for env, short in (("Pendulum-v1", "pendulum"), ("InvertedPendulum-v5", "inverted_pendulum")):
        rows = _query(
            tmp_path / f"{short}.db",
            "select algo, seed, status, config from runs where group_name = ?",
            f"small-{short}",
        )
        assert sorted((a, s) for a, s, _, _ in rows) == sorted(
            (a, s) for a in ("ddpg", "multi") for s in (0, 1, 2)
        )
        assert {status for _, _, status, _ in rows} == {"finished"}
        for algo, _, _, config in rows:  # the tuned value and the method's own settings
            settings = json.loads(config)
            method = "multi-n2" if algo == "multi" else "ddpg"
            assert settings["ou_dt"] == chosen[env][method]["ou_dt"]
            assert settings["agents"] == (2 if algo == "multi" else 1)
    again = _invoke("study", "run", str(path))  # everything kept, nothing trained
    assert "6 kept, 0 resumed, 0 new" in again.stderr

    out = tmp_path / "report"
    shown = _invoke("study", "report", str(path), "--out", str(out), "--format", "json")
    everything = json.loads(shown.stdout)
    records = [r for r in everything if "table" not in r]  # the comparison's own records
    assert {r["table"] for r in everything if "table" in r} == {"variance"}  # no sparse env
    methods = {(r["env_id"], r["method"]) for r in records if r["env_id"] != "aggregate"}
    assert {(r["method"], r["algo"]) for r in everything} == {
        ("ddpg", "ddpg"),
        ("multi-n2", "multi"),
    }
    assert methods == {
        (e, m) for e in ("Pendulum-v1", "InvertedPendulum-v5") for m in ("ddpg", "multi-n2")
    }
    for r in records:
        if r["env_id"] != "aggregate" and r["method"] == "ddpg":
            assert 0.0 <= r["p_improvement"] <= 1.0 and 0.0 < r["p_value"] <= 1.0
            assert r["last_quarter_mean"] is not None
    # every verdict word follows its exact p after Holm over the score family
    judged = [r for r in records if r.get("family") == "scores"]
    assert len(judged) == 6  # 2 envs and the aggregate, at 2 clocks, against ddpg
    adjusted = verdicts.holm([r["p_value"] for r in judged])
    for r, holm_p in zip(judged, adjusted, strict=True):
        assert r["p_adjusted"] == pytest.approx(holm_p)
        assert (r["verdict"] == "no clear difference") == (holm_p >= verdicts.ALPHA)
        if r["env_id"] != "aggregate":  # the aggregate has no scores of its own to resample
            assert r["seeds_cannot_decide"] is True  # 3 seeds: p is at least 0.1
    text = (out / "report.md").read_text()
    assert "### Pendulum-v1 at 600 env steps" in text and "P(multi-n2 > method)" in text
    assert "3 seeds cannot reach p < " in text
    # the plan reads that report back: what each undecided comparison asks, and its cost
    planned = _invoke("study", "plan", str(path), "--report", str(out / "report.json"))
    assert "Pendulum-v1:" in planned.stdout and "3 seeds cannot reach" in planned.stdout
    asked = [line for line in planned.stdout.splitlines() if "seeds per method:" in line]
    assert all("run(s) kept" in line and "to train" in line for line in asked)
    assert all("estimate:" in line for line in asked if "0 to train" not in line)
    assert "| ddpg | 3* |" in text and "A seed count marked *: 3 or 4 seeds" in text
    for figure in ("figure4_env_steps.png", "figure4_agent_steps.png", "sigma.png"):
        image = iio.imread(out / figure)
        assert image.shape[0] > 300 and image[..., :3].std() > 20, figure


def test_settings_come_from_defaults_env_file_study_file_then_cli_in_that_order(
    tmp_path: Path,
) -> None:
    text = SMALL.replace("hidden = 16", "hidden = 16\ncritic_layer_norm = true\nsigma0 = 0.05")
    study = studies.load(_write(tmp_path, text))
    config = studies.cell(study, "Pendulum-v1", "multi-n2", 0, {"ou_dt": 1.0}).config
    assert config.critic_layer_norm is True  # a TOML bool stays a bool
    assert config.sigma0 == 0.05  # the study file over the env file's 0.1
    assert config.eval_every == 200  # the study's env table over the env file's 2000
    inverted = studies.cell(study, "InvertedPendulum-v5", "ddpg", 0, {}).config
    assert inverted.actor_lr == 1e-4 != TrainConfig().actor_lr  # the env file's, over 1e-3
    assert config.agents == 2 and config.ou_dt == 1.0  # the method's entry, then tuned
    over = studies.cell(study, "Pendulum-v1", "multi-n2", 0, {}, extra={"sigma0": 0.2})
    assert over.config.sigma0 == 0.2  # the CLI over everything
    plain = studies.cell(study, "Pendulum-v1", "ddpg", 0, {})
    assert plain.config.agents == 1  # agents = 2 is multi-n2's alone


TUNE_SPACE = "[tune.space.ddpg]\nou_dt = [0.01, 1.0]"
PENDULUM_BUDGET = 'steps = 600\neval_every = 200\n\n[env."Inv'


def _own_seeds(seeds: str) -> str:
    """Pendulum's table with seeds of its own."""
    return PENDULUM_BUDGET.replace("\n\n", f"\nseeds = {seeds}\n\n")


BAD_STUDIES = [
    (('name = "small"', 'nmae = "small"'), "study.toml: nmae: unknown key; did you mean name?"),
    (('algo = "ddpg" }', 'algo = "sac" }'), "methods.ddpg.algo: unknown algo 'sac'"),
    (
        ('{ algo = "ddpg" }', '{ algo = "ddpg", agents = 3 }'),
        "methods.ddpg on Pendulum-v1: --agents 3",
    ),
    (("[tune.space.ddpg]", "[tune.space.nope]"), "tune.space.nope: is not a method"),
    (("[settings]", "[settings]\nlr = 1e-3"), "settings.lr: unknown setting; did you mean"),
    (("seeds = [100, 101, 102]", "seeds = [2, 100]"), "tune.seeds: seed 2 is also a study seed"),
    ((TUNE_SPACE, "[tune.space.ddpg]"), "tune.space.ddpg: is an empty search space"),
    ((PENDULUM_BUDGET, _own_seeds("[0, 100]")), "tune.seeds: seed 100 is also a study seed"),
    ((PENDULUM_BUDGET, _own_seeds("0")), 'env."Pendulum-v1".seeds: must be a count'),
    ((PENDULUM_BUDGET, PENDULUM_BUDGET.replace("600", "80")), "is not above learning_starts (100)"),
    (('budget = "1/2"', 'budget = "1/10"'), "tune.budget: 60 tuning steps on Pendulum-v1"),
    ((TUNE_SPACE, TUNE_SPACE.replace("[0.01, 1.0]", "{low = 0.01, high = 1.0}")), "needs sampler"),
    (('[env."Pendulum-v1"]', '[env."Nope-v0"]'), "env.\"Nope-v0\": unknown env id 'Nope-v0'"),
    (
        ('multi-n2 = { algo = "multi", agents = 2 }', 'multi-n2 = { algo = "ddpg" }'),
        "methods.multi-n2: has the same settings as methods.ddpg on Pendulum-v1",
    ),
]


@pytest.mark.parametrize(("change", "message"), BAD_STUDIES)
def test_a_bad_study_file_is_one_line_naming_the_file_and_key_and_writes_nothing(
    tmp_path: Path, change: tuple[str, str], message: str
) -> None:
    assert change[0] in SMALL
    path = _write(tmp_path, SMALL.replace(*change))
    for command in ("tune", "run", "report"):
        result = runner.invoke(app, ["study", command, str(path)])
        assert result.exit_code == 1, result.output
        assert message in result.stderr and result.stderr.count("\n") == 1, result.stderr
        assert str(path) in result.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["study.toml"]


def test_run_dry_run_plans_every_cell_and_creates_nothing(tmp_path: Path) -> None:
    path = _write(tmp_path)
    (tmp_path / "study-tuned.toml").write_text('["Pendulum-v1"."ddpg"]\nou_dt = 1.0\n')
    result = _invoke("study", "run", str(path), "--dry-run", "--envs", "Pendulum-v1")
    out = result.stdout
    assert "Pendulum-v1: group small-pendulum" in out and "6 cells, 0 kept, 0 resumed, 6 new" in out
    assert "multi-n2 seed 2" in out and "600 env steps each" in out
    assert sorted(p.name for p in tmp_path.iterdir()) == ["study-tuned.toml", "study.toml"]


def _stored_cells(path: Path, cells: list[tuple[str, int, dict[str, Any]]]) -> Path:
    """Pendulum-v1's database of the small study with a finished run for each (method,
    seed, settings changed from the cell's) in its group, as `study run` would store it."""
    from mddpg_cli.store import Store

    study = studies.load(path)
    db = path.parent / "pendulum.db"
    store = Store(str(db))
    for method, seed, changed in cells:
        (job,) = studies.jobs_for(study, "Pendulum-v1", [method], (seed,), {})
        config = dataclasses.replace(job.config, **changed).to_dict()
        run_id = store.create_run(config, device="cpu", group="small-pendulum", name=job.label)
        store.sink(run_id).end("finished", None)
    store.engine.dispose()
    return db


def test_the_plan_names_each_run_it_leaves_out_and_how_it_differs(tmp_path: Path) -> None:
    path = _write(tmp_path)
    (tmp_path / "study-tuned.toml").write_text("")
    _stored_cells(path, [("ddpg", 0, {}), ("multi-n2", 1, {"ou_dt": 0.5, "hidden": 24})])
    out = _invoke("study", "run", str(path), "--dry-run", "--envs", "Pendulum-v1").stdout
    said = " ".join(out.split())
    assert "6 cells, 1 kept, 0 resumed, 5 new" in said
    assert "1 stored run(s) of the group match no cell (other settings) and are left out" in said
    assert (
        "run 2 (multi seed 1, nearest multi-n2 seed 1): hidden 24 (the cell's 16), "
        "ou_dt 0.5 (the cell's 0.01)"
    ) in said, said


@pytest.mark.parametrize(
    ("stored", "why"),
    [
        ([], "no runs of it in group small-pendulum"),
        (
            [("multi-n2", 0, {"agents": 3})],
            "1 run(s) of its algo (multi) in group small-pendulum have other settings; "
            "`mddpg study run study.toml --dry-run` names each and how it differs",
        ),
    ],
)
def test_the_report_names_each_method_with_no_runs_and_why(
    tmp_path: Path, stored: list[tuple[str, int, dict[str, Any]]], why: str
) -> None:
    from mddpg_cli import study_report

    path = _write(tmp_path)
    (tmp_path / "study-tuned.toml").write_text("")
    _stored_cells(path, [("ddpg", 0, {}), *stored])
    study = studies.load(path)
    assert study_report.empty_methods(study, study_report.groups(study)) == [
        f"Pendulum-v1 multi-n2: {why}",
        "InvertedPendulum-v5: no runs with the study's settings yet",
    ]


def test_an_env_of_its_own_seeds_gets_them_and_the_other_envs_the_files(tmp_path: Path) -> None:
    path = _write(tmp_path, SMALL.replace(PENDULUM_BUDGET, _own_seeds("5")))
    (tmp_path / "study-tuned.toml").write_text("")
    out = _invoke("study", "run", str(path), "--dry-run").stdout
    assert "small-pendulum" in out and "10 cells, 0 kept, 0 resumed, 10 new" in out
    assert "multi-n2 seed 4" in out
    assert "small-inverted_pendulum" in out and "6 cells, 0 kept, 0 resumed, 6 new" in out


def test_a_study_of_two_envs_in_one_database_keeps_the_runs_of_both(tmp_path: Path) -> None:
    # The command opens the database once per env while the first env's store is still
    # open: reading the file's header through a handle of its own dropped SQLite's locks,
    # and the second env's runs were lost from the WAL as their workers closed it.
    one_file = SMALL.split("[tune]")[0].replace('db = "{env}.db"', 'db = "runs.db"')
    path = _write(tmp_path, one_file.replace("seeds = 3", "seeds = 1"))
    done = subprocess.run(
        [sys.executable, "-m", "mddpg_cli.cli", "study", "run", str(path)],
        capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    stored = _query(tmp_path / "runs.db", "select group_name, status from runs order by id")
    assert (
        stored
        == [("small-pendulum", "finished")] * 2 + [("small-inverted_pendulum", "finished")] * 2
    )
    said = " ".join(done.stderr.split())  # off a terminal: a line per run that ends
    assert re.search(r"run [34] \(InvertedPendulum-v5 \S+ seed 0\) finished", said), said


def test_plan_without_a_report_is_one_line_naming_the_report_to_write(tmp_path: Path) -> None:
    path = _write(tmp_path)
    result = runner.invoke(app, ["study", "plan", str(path)])
    assert result.exit_code == 1 and result.stderr.count("\n") == 1
    assert "no report at" in result.stderr and "mddpg study report" in result.stderr
    (tmp_path / "report.json").write_text("{not json")
    broken = runner.invoke(
        app, ["study", "plan", str(path), "--report", str(tmp_path / "report.json")]
    )
    assert broken.exit_code == 1 and "is not a report.json" in broken.stderr


def test_report_refuses_a_study_without_runs_before_it_imports_the_figures(
    tmp_path: Path,
) -> None:
    path = _write(tmp_path)
    watch = (
        "import atexit, sys; atexit.register(lambda: print('matplotlib' in sys.modules, "
        f"file=sys.stderr)); sys.argv = ['mddpg', 'study', 'report', {str(path)!r}]; "
        "from mddpg_cli.cli import main; main()"
    )
    done = subprocess.run([sys.executable, "-c", watch], capture_output=True, text=True)
    assert done.returncode == 1
    assert done.stderr.splitlines() == [
        f"error: no env of {path} has runs yet; run `mddpg study run {path}` first.",
        "False",  # matplotlib (and the figures' other imports) never loaded
    ]


def test_run_refuses_a_study_whose_tuning_has_not_run(tmp_path: Path) -> None:
    result = runner.invoke(app, ["study", "run", str(_write(tmp_path))])
    assert result.exit_code == 1
    assert "no tuned settings yet" in result.stderr and "mddpg study tune" in result.stderr


def _tuning_under_way(tmp_path: Path) -> tuple[Path, subprocess.Popen[str], Path]:
    """`mddpg study tune` of a small study in a process (and session) of its own, once
    some run of it has checkpoints behind it: the study file, the process, its db."""
    text = SMALL.replace(PENDULUM_BUDGET, PENDULUM_BUDGET.replace("600", "4000"))
    text = text.replace("seeds = [100, 101, 102]", "seeds = [100, 101]\nparallel = 2")
    path = _write(tmp_path, text)
    command = [sys.executable, "-m", "mddpg_cli.cli", "study", "tune", str(path)]
    process = subprocess.Popen(
        [*command, "--envs", "Pendulum-v1"],
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    db = tmp_path / "study-tuning.db"
    while True:  # a state, however long a busy machine takes to reach it
        assert process.poll() is None, process.communicate()[1]  # ended before it got there
        time.sleep(0.5)
        try:
            if _query(db, "select count(*) from runs where env_steps >= 400")[0][0]:
                return path, process, db
        except sqlite3.OperationalError:  # the database or its tables are not made yet
            continue


def _live_in_group(group: int) -> list[int]:
    """The processes of process group `group` that are still alive (a zombie, killed and
    waiting for its parent to reap it, is not)."""
    alive = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue  # ended meanwhile
        if int(fields[2]) == group and fields[0] not in ("Z", "X"):
            alive.append(int(stat.parent.name))
    return alive


def _kill_9(process: subprocess.Popen[str]) -> None:
    """kill -9 the process and every worker of its session, as in a crash, and wait until
    none of them is alive: a worker still dying would read as a run still training."""
    os.killpg(process.pid, signal.SIGKILL)
    process.communicate()
    while _live_in_group(process.pid):
        time.sleep(0.1)


@pytest.mark.slow
def test_tuning_resumes_after_kill_9_without_training_a_run_twice(tmp_path: Path) -> None:
    path, process, db = _tuning_under_way(tmp_path)
    _kill_9(process)  # the tuning and its workers, as in a crash
    assert _query(db, "select count(*) from runs where status = 'running'")[0][0] > 0
    result = _invoke("study", "tune", str(path), "--envs", "Pendulum-v1")
    runs = _query(db, "select group_name, seed, status from runs")
    assert len(runs) == 8 and {s for _, _, s in runs} == {"finished"}  # 4 trials x 2 seeds
    assert len({(g, s) for g, s, _ in runs}) == 8  # no cell trained twice
    assert "(chosen)" in result.stdout
    said = " ".join(result.stderr.split())
    assert "resuming " in said and " of 2,000 env steps" in said, said  # and from where


@pytest.mark.slow
def test_a_trial_with_another_method_s_settings_waits_for_it_and_is_read_not_trained(
    tmp_path: Path,
) -> None:
    """ddpg-a (ou_dt 1) tunes ou_sigma, ddpg-b (ou_sigma 0.3) tunes ou_dt: their trials at
    ou_sigma 0.3 and ou_dt 1 are the same runs, and the first two to start (two at once)."""
    methods = 'ddpg = { algo = "ddpg" }\nmulti-n2 = { algo = "multi", agents = 2 }'
    spaces = "[tune.space.ddpg]\nou_dt = [0.01, 1.0]\n\n[tune.space.multi-n2]\nou_dt = [0.01, 1.0]"
    assert methods in SMALL and spaces in SMALL
    ablation = 'ddpg-a = { algo = "ddpg", ou_dt = 1.0 }\nddpg-b = { algo = "ddpg", ou_sigma = 0.3 }'
    own = "[tune.space.ddpg-a]\nou_sigma = [0.3]\n\n[tune.space.ddpg-b]\nou_dt = [1.0, 0.01]"
    text = SMALL.replace(methods, ablation).replace(spaces, own)
    text = text.replace('challenger = "multi-n2"', 'challenger = "ddpg-b"')
    text = text.replace("seeds = [100, 101, 102]", "seeds = [100]\nparallel = 2")
    path = _write(tmp_path, text)
    done = _invoke("study", "tune", str(path), "--envs", "Pendulum-v1")
    runs = _query(tmp_path / "study-tuning.db", "select group_name, status from runs")
    assert len(runs) == 2 and {s for _, s in runs} == {"finished"}  # 3 trials, 2 settings
    said = " ".join(done.stderr.split())
    assert "read from study-tuning.db" in said and "still running" not in said


@pytest.mark.slow
def test_a_pruned_trial_stops_early_and_is_marked_pruned_in_the_run_database(
    tmp_path: Path,
) -> None:
    # A trial's return scales with its episodes' length here, so the long ones lose.
    text = SMALL.replace(PENDULUM_BUDGET, PENDULUM_BUDGET.replace("600", "3000"))
    text = text.replace("seeds = [100, 101, 102]", "seeds = [100]\nparallel = 1\nprune = true")
    text = text.replace("evaluations = 3", "evaluations = 10")
    text = text.replace(
        "[tune.space.ddpg]\nou_dt = [0.01, 1.0]",
        "[tune.space.ddpg]\nmax_episode_steps = [20, 25, 30, 200, 180, 190]",
    )
    text = text.replace("[tune.space.multi-n2]\nou_dt = [0.01, 1.0]", "")
    path = _write(tmp_path, text)
    _invoke("study", "tune", str(path), "--envs", "Pendulum-v1")
    runs = _query(
        tmp_path / "study-tuning.db",
        "select group_name, status, env_steps, budget, message, checkpoint_path from runs",
    )
    pruned = [r for r in runs if r[1] == "pruned"]
    assert pruned, runs
    for _, _, steps, budget, message, checkpoint in pruned:
        assert steps < budget and "pruned by the median pruner" in message and checkpoint is None
    assert {r[1] for r in runs} <= {"finished", "pruned"}


@pytest.mark.skipif(not (PAPER / "tuning.db").exists(), reason="the study's tuning is not run")
def test_the_paper_study_tuning_is_reproduced_from_its_shipped_trials(tmp_path: Path) -> None:
    text = (PAPER / "paper.toml").read_text()
    (tmp_path / "tuning.db").write_bytes((PAPER / "tuning.db").read_bytes())
    path = _write(tmp_path, text)
    _invoke("study", "tune", str(path))
    assert tomllib.loads((tmp_path / "tuned.toml").read_text()) == tomllib.loads(
        (PAPER / "tuned.toml").read_text()
    )
    assert _query(tmp_path / "tuning.db", "select count(*) from runs") == [(120,)]  # read only
    # tuned again over a tuned.toml that says the same: the file is left byte for byte
    shipped = "# kept as it is\n" + (PAPER / "tuned.toml").read_text()
    (tmp_path / "tuned.toml").write_text(shipped)
    _invoke("study", "tune", str(path))
    assert (tmp_path / "tuned.toml").read_text() == shipped


@pytest.mark.slow
def test_tpe_samples_a_range_on_a_log_scale_for_its_number_of_trials(tmp_path: Path) -> None:
    text = SMALL.replace(
        "[tune]\nseeds = [100, 101, 102]", '[tune]\nseeds = [100]\nsampler = "tpe"\ntrials = 2'
    )
    text = text.replace(
        TUNE_SPACE, "[tune.space.ddpg]\nactor_lr = { low = 1e-4, high = 1e-3, log = true }"
    )
    text = text.replace("[tune.space.multi-n2]\nou_dt = [0.01, 1.0]", "")
    path = _write(tmp_path, text)
    result = _invoke("study", "tune", str(path), "--envs", "Pendulum-v1")
    rows = [line for line in result.stdout.splitlines() if "actor_lr=" in line]
    assert len(rows) == 2 and all("| complete" in line for line in rows)
    chosen = tomllib.loads((tmp_path / "study-tuned.toml").read_text())["Pendulum-v1"]
    assert 1e-4 <= chosen["ddpg"]["actor_lr"] <= 1e-3
    assert "multi-n2" not in chosen  # nothing to tune for it: it keeps its settings
    configs = _query(tmp_path / "study-tuning.db", "select config from runs")
    rates = [json.loads(c)["actor_lr"] for (c,) in configs]  # multi-n2 has nothing to tune
    assert len(set(rates)) == len(rates) == 2 and all(1e-4 <= r <= 1e-3 for r in rates)


@pytest.mark.slow
def test_a_study_runs_on_a_real_local_ray_instance_as_locally(tmp_path: Path) -> None:
    text = SMALL.replace('[env."InvertedPendulum-v5"]\nsteps = 600\neval_every = 200\n', "")
    text = text.replace("seeds = 3", "seeds = 2")
    path = _write(tmp_path, text)
    (tmp_path / "study-tuned.toml").write_text('["Pendulum-v1"."ddpg"]\nou_dt = 1.0\n')
    _invoke("study", "run", str(path), "--backend", "ray")
    _invoke("study", "run", str(path), "--db", str(tmp_path / "local.db"))
    sql = "select algo, seed, final_return from runs order by algo, seed"
    on_ray = _query(tmp_path / "pendulum.db", sql)
    assert len(on_ray) == 4 and on_ray == _query(tmp_path / "local.db", sql)


@pytest.mark.slow
def test_kill_stops_the_tuning_with_its_workers_and_the_same_command_resumes(
    tmp_path: Path,
) -> None:
    path, process, db = _tuning_under_way(tmp_path)
    process.send_signal(signal.SIGTERM)  # `kill PID` of the tuning alone
    _, stderr = process.communicate()  # it ends once its workers stopped at an episode end
    assert process.returncode == 130 and "continue with `mddpg study tune" in stderr, stderr
    for (pid,) in _query(db, "select distinct pid from runs"):  # no worker of it is left
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
    statuses = {s for (s,) in _query(db, "select status from runs")}
    assert "running" not in statuses and "interrupted" in statuses
    _invoke("study", "tune", str(path), "--envs", "Pendulum-v1")
    runs = _query(db, "select group_name, seed, status from runs")
    assert len(runs) == 8 and {s for _, _, s in runs} == {"finished"}


SHIPPED = [PAPER / "paper.toml", PAPER.parent / "sparse" / "sparse.toml"]


@pytest.mark.slow
@pytest.mark.parametrize("study", SHIPPED, ids=lambda p: p.stem)
def test_a_shipped_report_is_what_the_code_writes_and_reading_it_leaves_the_tree_clean(
    study: Path,
) -> None:
    """Regenerated from the shipped databases (in a subprocess, as a user runs it), the
    report is the shipped one line for line, and the study's folder is as it was: no
    database written, no -wal or -shm file left behind. The tables need no simulation,
    so this holds on any CPU."""
    sys.path.insert(0, str(PAPER.parent))
    try:
        from check_reports import check  # experiments/check_reports.py
    finally:
        sys.path.remove(str(PAPER.parent))
    assert check(study) == []
