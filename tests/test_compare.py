"""`mddpg compare`: a real grid in worker processes into one SQLite file, and its report."""

from __future__ import annotations

import dataclasses
import json
import os
import re
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from mddpg_cli import cost, grid
from mddpg_cli.cli import app
from mddpg_cli.commands import grid_run
from mddpg_cli.stats import iqm, mean_ci, probability_of_improvement
from tests.conftest import GRID_ARGS, connected

runner = CliRunner()


def test_every_run_of_the_grid_completes_into_one_file(grid_db: tuple[Path, str, Any]) -> None:
    db, group, result = grid_db
    with connected(db) as con:
        runs = con.execute(
            "select env_id, algo, seed, status, env_steps, group_name from runs order by id"
        ).fetchall()
    assert len(runs) == 12
    cells = {(env, algo, seed) for env, algo, seed, *_ in runs}
    assert cells == {
        (env, algo, seed)
        for env in ("Pendulum-v1", "InvertedPendulum-v5")
        for algo in ("ddpg", "ddpg-param", "multi")
        for seed in (0, 1)
    }
    assert {(status, steps, g) for *_, status, steps, g in runs} == {("finished", 600, group)}
    assert "locked" not in result.output


def test_off_a_terminal_the_closing_line_starts_a_line_of_its_own(
    grid_db: tuple[Path, str, Any],
) -> None:
    _, group, result = grid_db  # CliRunner: stderr is not a terminal
    assert f"\ngroup {group} finished in " in result.stderr, result.stderr[-300:]


def test_off_a_terminal_the_log_says_each_run_that_ends_and_how_far_the_grid_is(
    grid_db: tuple[Path, str, Any],
) -> None:
    _, group, result = grid_db
    said = " ".join(result.stderr.split())  # the console wraps at 80 columns
    for env in ("Pendulum-v1", "InvertedPendulum-v5"):
        for algo in ("ddpg", "ddpg-param", "multi"):
            for seed in (0, 1):
                assert f"({env} {algo} seed {seed}) finished at 600 env steps, last eval " in said
    progress = re.findall(r"tiny: (\d+) of 12 run\(s\) ended, ([\d,]+) of 7,200 env steps", said)
    assert progress[-1] == ("12", "7,200"), said[-600:]  # the last line: all of it done
    ended = [int(n) for n, _ in progress]
    steps = [int(s.replace(",", "")) for _, s in progress]
    assert ended == sorted(ended) and steps == sorted(steps)  # it only goes forward
    assert f"{group}: 12/12 finished" in result.stderr  # then the table a terminal shows


def test_the_report_has_every_env_and_method_with_statistics(
    grid_db: tuple[Path, str, Any],
) -> None:
    db, group, first = grid_db
    result = runner.invoke(
        app,
        [
            "compare",
            "--report",
            "--group",
            group,
            "--db",
            str(db),
            "--out",
            str(db.parent / "again.png"),
        ],
    )
    assert result.exit_code == 0, result.output
    out = result.stdout
    for word in (
        "Pendulum-v1",
        "InvertedPendulum-v5",
        "ddpg-param",
        "95% CI",
        "IQM",
        "AUC",
        "P(multi > method)",
        "not reached",
    ):
        assert word in out, word
    assert (db.parent / "again.png").stat().st_size > 10_000
    assert out.split("figure")[0] in first.stdout  # the same table as at the end of the grid


def test_the_grid_trains_as_packs_of_runs_that_share_their_update_settings(
    grid_db: tuple[Path, str, Any],
) -> None:
    db, _, result = grid_db
    with connected(db) as con:
        packs = con.execute(
            "select env_id, pack, count(*) from runs group by env_id, pack order by env_id"
        ).fetchall()
    # --jobs 2 and --pack auto: each env's 6 runs split into 2 packs of 3, one per worker.
    assert [(env, n) for env, _, n in packs] == [("InvertedPendulum-v5", 3)] * 2 + [
        ("Pendulum-v1", 3)
    ] * 2
    assert all(pack is not None for _, pack, _ in packs)
    assert len({pack for _, pack, _ in packs}) == 4
    assert "in 4 pack(s)" in result.stderr


def test_dry_run_prints_the_packs_and_an_estimate_and_creates_nothing(
    grid_db: tuple[Path, str, Any], tmp_path: Path
) -> None:
    db, _, _ = grid_db
    args = ["compare", "--envs", "Pendulum-v1", "--seeds", "3", "--steps", "900", "--dry-run"]
    fresh = runner.invoke(app, [*args, "--db", str(tmp_path / "new.db"), "--set", "hidden=32"])
    assert fresh.exit_code == 0, fresh.output
    plan = fresh.stdout.splitlines()
    assert sum(line.startswith("pack ") for line in plan) == 2
    assert "estimate: under a minute" in fresh.stdout
    assert "rates measured over 0.2 s of training per pack shape)" in fresh.stdout
    assert not (tmp_path / "new.db").exists()
    known = runner.invoke(app, [*args, "--db", str(db), *GRID_ARGS[8:]])  # the grid's --set
    assert known.exit_code == 0, known.output
    assert "900 env steps each" in known.stdout
    assert "to 2 finished pack(s) of its shapes in the database" in known.stdout
    with connected(db) as con:
        assert con.execute("select count(*) from runs").fetchone()[0] == 12  # nothing new


def test_a_grid_of_hours_says_so_before_it_starts(tmp_path: Path) -> None:
    args = ["compare", "--envs", "HalfCheetah-v5", "--seeds", "5", "--steps", "1000000"]
    args += ["--set", "compile=off", "--pack", "none"]  # the wording is the point
    result = runner.invoke(app, [*args, "--dry-run", "--db", str(tmp_path / "new.db")])
    assert result.exit_code == 0, result.output
    assert "hours (several hours) for 15 pack(s), 2 at once" in result.stdout.replace("\n", " ")


def test_the_grid_prints_its_estimate_when_it_starts(grid_db: tuple[Path, str, Any]) -> None:
    _, _, result = grid_db
    assert "estimate: under a minute for 4 pack(s), 2 at once" in result.stderr


def _wide_jobs(seeds: int) -> list[grid.Job]:
    return grid.build_grid(["Pendulum-v1"], ["ddpg"], seeds, 900, {"hidden": 256})


@pytest.mark.parametrize(("pack_s", "packed"), [(0.5e-3, True), (2e-3, False)])
def test_auto_packs_wide_networks_where_a_pack_measured_faster_on_this_machine(
    pack_s: float, packed: bool
) -> None:
    """The measured rates decide: kept rates that price an agent step at 1 ms alone and
    `pack_s` in a pack of 3 pack the runs (or not), and the note says why."""
    (config,) = (job.config for job in _wide_jobs(1))
    one = dataclasses.replace(config, algo="ddpg", agents=1)
    cost.keep_rates([one], cost.Measured(cost.Rates(1e-3, 0.0, 0.0, 1e-5), 1, 1))
    trio = [dataclasses.replace(one, seed=k) for k in range(3)]
    cost.keep_rates(trio, cost.Measured(cost.Rates(pack_s, 0.0, 0.0, 1e-5), 1, 3))
    notes: list[str] = []
    packs = grid.into_packs(_wide_jobs(6), None, workers=2, notes=notes)
    assert [len(p) for p in packs] == ([3, 3] if packed else [1] * 6)
    (note,) = notes
    speed = f"{1e-3 / pack_s:.2f}x"
    assert note == (
        "Pendulum-v1, networks 256 wide: "
        + ("packed" if packed else "one process per run")
        + f" (a pack of 3 runs trained {speed} as fast per agent step as one run alone, "
        "measured on this machine)"
    )
    narrow = grid.build_grid(["Pendulum-v1"], ["ddpg"], 6, 900, {"hidden": 64})
    notes.clear()
    assert [len(p) for p in grid.into_packs(narrow, None, 2, notes)] == [3, 3] and not notes


def test_the_plan_says_what_auto_chose_for_wide_networks(tmp_path: Path) -> None:
    """A dry run measures nothing: a shape never measured here is planned packed and the
    note says the run measures it; once measured (kept), the plan says what auto chose."""
    args = ["compare", "--envs", "Pendulum-v1", "--seeds", "2", "--steps", "900", "--dry-run"]
    args += ["--jobs", "1", "--db", str(tmp_path / "new.db")]
    fresh = runner.invoke(app, args)
    assert fresh.exit_code == 0, fresh.output
    (note,) = [line for line in fresh.stdout.splitlines() if "networks 256 wide" in line]
    assert "planned packed; whether they pack is not measured on this machine yet" in note
    assert "measuring" not in fresh.stderr
    assert len([line for line in fresh.stdout.splitlines() if line.startswith("pack ")]) == 1
    jobs = grid.build_grid(["Pendulum-v1"], list(grid_run.Algo), 2, 900, None)
    grid.into_packs(jobs, None, 1, [], measure=True)  # what a run does first: measure
    again = runner.invoke(app, args)
    (note,) = [line for line in again.stdout.splitlines() if "networks 256 wide" in line]
    packs = [line for line in again.stdout.splitlines() if line.startswith("pack ")]
    assert len(packs) == (6 if "one process per run" in note else 1)  # 3 methods x 2 seeds
    assert "measured on this machine)" in note and "measuring" not in again.stderr
    helped = runner.invoke(app, ["compare", "--help"], env={"COLUMNS": "200"})
    assert "pack only where a pack measured faster than one run alone" in helped.stdout


def test_a_grid_takes_no_more_threads_than_the_free_cores_share_out(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Two packs at once asking for every core each get the cores shared out between
    them, and say so; the stored runs hold the threads they trained on."""
    monkeypatch.setattr(os, "getloadavg", lambda: (0.0, 0.0, 0.0))
    cores = grid_run.cores()
    db = tmp_path / "runs.db"
    result = runner.invoke(
        app,
        [
            "compare", "--envs", "Pendulum-v1", "--algos", "ddpg", "--seeds", "2",
            "--steps", "300", "--jobs", "2", "--pack", "1", "--db", str(db),
            "--set", "hidden=16", "--set", "batch_size=8", "--set", "threads=0",
        ],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    fit = max(1, cores // 2)
    said = f"--set threads=0 asks for {2 * cores} cores and {cores} of {cores} are free now"
    assert said in result.stderr.replace("\n", " ")
    with connected(db) as con:
        stored = [json.loads(c)["threads"] for (c,) in con.execute("select config from runs")]
    assert stored == [fit, fit]


def test_per_method_settings_and_first_seed_reach_only_their_runs(tmp_path: Path) -> None:
    db = tmp_path / "runs.db"
    result = runner.invoke(
        app,
        [
            "compare", "--envs", "Pendulum-v1", "--algos", "ddpg,multi", "--seeds", "1",
            "--first-seed", "100", "--steps", "600", "--db", str(db), "--group", "t",
            "--out", str(tmp_path / "t.png"), *GRID_ARGS[8:], "--set", "ddpg.ou_dt=1.0",
        ],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    with connected(db) as con:
        rows = con.execute("select algo, seed, config from runs order by algo").fetchall()
    assert [(algo, seed) for algo, seed, _ in rows] == [("ddpg", 100), ("multi", 100)]
    dts = {algo: json.loads(config)["ou_dt"] for algo, _, config in rows}
    assert dts == {"ddpg": 1.0, "multi": 0.01}


def test_a_used_group_name_is_refused(grid_db: tuple[Path, str, Any]) -> None:
    db, group, _ = grid_db
    result = runner.invoke(app, ["compare", *GRID_ARGS, "--group", group, "--db", str(db)])
    assert result.exit_code == 1 and "already has runs" in result.stderr


BAD = [
    (["--jobs", "0"], "--jobs must be at least 1"),
    (["--seeds", "0"], "--seeds must be at least 1"),
    (["--steps", "-1"], "--steps must be at least 1"),
    (["--envs", "Nope-v0"], "unknown env id"),
    (["--envs", ""], "--envs is empty"),
    (["--algos", "ddpg,sac"], "unknown algo 'sac'"),
    (["--set", "nonsense=1"], "unknown setting 'nonsense'"),
    (["--set", "hidden"], "must be KEY=VALUE"),
    (["--set", "seed=3"], "chosen by the grid"),
    (["--set", "hidden=-4"], "--hidden must be greater than 0"),
    (["--address", "ray://x:1"], "applies to --backend ray only"),
    (["--backend", "ray", "--address", "ray://127.0.0.1:1"], "cannot share a local SQLite"),
    (["--report"], "--report needs --group"),
    (["--report", "--group", "missing"], "no database at --db"),
    (["--out", "fig.jpeg"], "unknown suffix"),
    (["--pack", "some"], "--pack must be auto, none or a number"),
    (["--pack", "0"], "--pack must be auto, none or a number"),
    (["--set", "sac.ou_dt=1"], "'sac' is not a method"),
    (["--first-seed", "-1"], "--first-seed must be at least 0"),
]


@pytest.mark.parametrize(("args", "message"), BAD)
def test_bad_compare_input_is_one_line_and_writes_nothing(
    tmp_path: Path, args: list[str], message: str
) -> None:
    db = tmp_path / "runs.db"
    result = runner.invoke(
        app, ["compare", "--db", str(db), "--envs", "Pendulum-v1", "--steps", "100", *args]
    )
    assert result.exit_code == 1, result.output
    assert message in result.stderr and result.stderr.count("\n") == 1, result.stderr
    assert not db.exists()  # a refused grid creates no database


def test_statistics_follow_their_definitions() -> None:
    assert probability_of_improvement([3.0, 4.0], [1.0, 2.0]) == 1.0
    assert probability_of_improvement([1.0, 2.0], [3.0, 4.0]) == 0.0
    assert probability_of_improvement([1.0, 3.0], [2.0, 2.0]) == 0.5
    assert probability_of_improvement([2.0], [2.0]) == 0.5  # ties count half
    assert iqm([0.0, 1.0, 2.0, 3.0, 100.0, -100.0, 1.5, 2.5]) == pytest.approx(1.75)
    low, high = mean_ci([1.0, 2.0, 3.0, 4.0, 5.0])
    assert 1.0 <= low < 3.0 < high <= 5.0
    assert mean_ci([7.0]) == (7.0, 7.0)


def test_a_curve_is_cut_at_a_point_of_its_clock_and_never_extrapolated() -> None:
    import numpy as np

    from mddpg_cli.scores import until

    x, y = np.array([0.0, 10.0, 20.0]), np.array([0.0, 10.0, 30.0])
    cut_x, cut_y = until(x, y, 15.0)  # held at the evaluation of 10, not halfway to 30
    assert cut_x.tolist() == [0.0, 10.0, 15.0] and cut_y.tolist() == [0.0, 10.0, 10.0]
    assert [a.tolist() for a in until(x, y, 20.0)] == [x.tolist(), y.tolist()]
    with pytest.raises(ValueError):
        until(x, y, 25.0)


def test_no_number_of_a_table_is_a_return_that_no_evaluation_had() -> None:
    """A bimodal task (a policy scores about 90 or 1,000): every score, mean and AUC of a
    row is made of the returns the evaluations had, at whatever point the rows are cut."""
    import numpy as np
    import pandas as pd

    from mddpg_cli.scores import summarize

    steps = [0, 1000, 2000, 3000]
    curves = {1: [90.0, 1000.0, 90.0, 1000.0], 2: [90.0, 90.0, 1000.0, 1000.0]}
    runs = pd.DataFrame(
        {"run_id": [1, 2], "env_id": ["E", "E"], "algo": ["a", "a"], "seed": [0, 1]}
    )
    evals = pd.DataFrame(
        [
            {"run_id": r, "env_steps": x, "mean_return": y}
            for r, ys in curves.items()
            for x, y in zip(steps, ys, strict=True)
        ]
    )
    for at in (1000.0, 1500.0, 2440.0, 3000.0):
        (row,) = summarize(runs, evals, {"E": 500.0}, "env_steps", {"E": at})
        assert set(row.scores) <= {90.0, 1000.0}, at
        held = int(at // 1000)
        assert row.scores == (curves[1][held], curves[2][held])
        assert row.scored_at == (held * 1000.0, held * 1000.0)
    (row,) = summarize(runs, evals, {"E": 500.0}, "env_steps", {"E": 1500.0})
    # AUC: 90 held for 1,000 steps, then 1,000 (run 1) or 90 (run 2) for 500.
    assert row.auc == pytest.approx(np.mean([(90 * 1000 + 1000 * 500) / 1500, 90.0]))
    assert row.steps_to_threshold == 1000.0 and row.reached == 1


def test_aggregates_over_envs_normalize_and_use_a_stratified_bootstrap() -> None:
    import numpy as np

    from mddpg_cli.stats import aggregate_improvement, aggregate_iqm, normalized

    assert normalized(np.array([-1000.0, -600.0, -200.0]), -1000.0, -200.0).tolist() == [
        0.0,
        0.5,
        1.0,
    ]
    one, two = np.array([0.0, 1.0, 2.0, 3.0]), np.array([5.0, 6.0, 7.0, 8.0])
    # better on every run of every env: certain, whatever the resample
    assert aggregate_improvement([(one + 10, one), (two + 10, two)]) == (1.0, 1.0, 1.0)
    # the same runs: even odds, inside an interval that is not a point
    p, low, high = aggregate_improvement([(one, one), (two, two)])
    assert p == 0.5 and low < 0.5 < high
    # the IQM of the pooled runs; resampling inside each env keeps both envs in every sample
    value, low, high = aggregate_iqm([one, two])
    assert value == pytest.approx(iqm(np.concatenate([one, two])))
    assert 2.0 <= low < value < high <= 6.0


def test_the_report_aggregates_envs_with_a_score_range_at_3_seeds_or_more() -> None:
    from mddpg_cli.report import aggregate
    from mddpg_cli.scores import Row

    def row(env: str, algo: str, scores: list[float]) -> Row:
        return Row(
            env,
            algo,
            len(scores),
            1.0,
            tuple(scores),
            (1.0, 1.0),
            0,
            None,
            None,
            0,
            0,
            None,
            0,
            None,
        )

    rows = [
        row("Pendulum-v1", "ddpg", [-1207.6, -1207.6, -1207.6]),  # the random policy: 0
        row("Pendulum-v1", "multi", [-140.0, -140.0, -140.0]),  # the stated best: 1
        row("InvertedPendulum-v5", "ddpg", [5.2, 5.2, 5.2]),
        row("InvertedPendulum-v5", "multi", [1000.0, 1000.0, 1000.0]),
        row("Hopper-v5", "ddpg", [0.0, 0.0, 0.0]),  # no settings file, no score range: left out
    ]
    ddpg, multi = aggregate(rows)
    assert (ddpg.algo, ddpg.envs, ddpg.runs) == ("ddpg", 2, 6)
    assert (ddpg.iqm, ddpg.iqm_low, ddpg.iqm_high) == pytest.approx((0.0, 0.0, 0.0))
    assert multi.iqm == pytest.approx(1.0) and multi.p_improvement is None
    assert (ddpg.p_improvement, ddpg.p_low, ddpg.p_high) == (1.0, 1.0, 1.0)
    # both envs at P = 1 (or both at 0): 1 of the C(6, 3) = 20 splits of each, squared, twice
    assert ddpg.p_value == pytest.approx(2 * (1 / 20) ** 2)
    assert aggregate([r for r in rows if r.env == "Pendulum-v1"]) == []  # one env: none
    two_seeds = [row(r.env, r.algo, list(r.scores[:2])) for r in rows]
    assert aggregate(two_seeds) == []  # below 3 seeds: no interval, so no aggregate


SMALL = [
    "--envs",
    "Pendulum-v1",
    "--algos",
    "ddpg,multi",
    "--seeds",
    "1",
    "--steps",
    "400",
    "--jobs",
    "2",
    "--set",
    "hidden=32",
    "--set",
    "eval_every=200",
    "--set",
    "learning_starts=100",
    "--set",
    "eval_episodes=1",
]


def _statuses(store_target: str, group: str) -> list[tuple[str, str, int]]:
    from mddpg_cli.store import RunFilter, Store

    return [
        (r.algo, r.status, r.env_steps) for r in Store(store_target).runs(RunFilter(group=group))
    ]


def test_the_grid_runs_as_tasks_of_a_real_local_ray_instance(tmp_path: Path) -> None:
    db = tmp_path / "ray.db"
    result = runner.invoke(
        app,
        [
            "compare",
            *SMALL,
            "--backend",
            "ray",
            "--group",
            "on-ray",
            "--db",
            str(db),
            "--out",
            str(tmp_path / "ray.png"),
        ],
    )
    assert result.exit_code == 0, result.output
    assert sorted(_statuses(str(db), "on-ray")) == [
        ("ddpg", "finished", 400),
        ("multi", "finished", 400),
    ]
    assert (tmp_path / "ray.png").stat().st_size > 10_000


def test_ray_and_local_backends_give_the_same_returns(tmp_path: Path) -> None:
    from mddpg_cli.store import RunFilter, Store

    finals = {}
    for backend in ("local", "ray"):
        db = tmp_path / f"{backend}.db"
        result = runner.invoke(
            app,
            [
                "compare",
                *SMALL,
                "--backend",
                backend,
                "--group",
                "g",
                "--db",
                str(db),
                "--out",
                str(tmp_path / f"{backend}.png"),
            ],
        )
        assert result.exit_code == 0, result.output
        finals[backend] = sorted(
            (r.algo, r.final_return) for r in Store(str(db)).runs(RunFilter(group="g"))
        )
    assert finals["local"] == finals["ray"]


def test_a_tiny_grid_runs_into_postgresql(postgres_url: str, tmp_path: Path) -> None:
    from tests.postgres import new_database

    url = new_database(postgres_url, "grid")
    result = runner.invoke(
        app, ["compare", *SMALL, "--group", "pg", "--db", url, "--out", str(tmp_path / "pg.png")]
    )
    assert result.exit_code == 0, result.output
    assert sorted(_statuses(url, "pg")) == [("ddpg", "finished", 400), ("multi", "finished", 400)]
    report = runner.invoke(
        app,
        ["compare", "--report", "--group", "pg", "--db", url, "--out", str(tmp_path / "pg2.png")],
    )
    assert report.exit_code == 0 and "Pendulum-v1" in report.stdout


# ------------------------------------------------------------- report formats
def _final_scores(db: Path, group: str) -> dict[tuple[str, str], list[float]]:
    """Each finished run's last evaluation, straight from SQL, by (env, algo)."""
    with connected(db) as con:
        found = con.execute(
            "select r.env_id, r.algo, e.mean_return from runs r join evaluations e"
            " on e.run_id = r.id where r.group_name = ? and r.status = 'finished' and"
            " e.idx = (select max(idx) from evaluations where run_id = r.id)",
            (group,),
        ).fetchall()
    scores: dict[tuple[str, str], list[float]] = {}
    for env, algo, value in found:
        scores.setdefault((env, algo), []).append(value)
    return scores


def _report(db: Path, group: str, *args: str) -> Any:
    return runner.invoke(
        app,
        [
            *("compare", "--report", "--group", group, "--db", str(db)),
            *("--out", str(db.parent / f"{group}-again.png"), *args),
        ],
    )


def test_without_out_the_figure_lands_beside_the_database(
    grid_db: tuple[Path, str, Any], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    db, group, _ = grid_db
    monkeypatch.chdir(tmp_path)
    result = runner.invoke(app, ["compare", "--report", "--group", group, "--db", str(db)])
    assert result.exit_code == 0, result.output
    figure = db.parent / f"{group}.png"
    assert str(figure) in result.stderr and figure.stat().st_size > 10_000
    assert list(tmp_path.iterdir()) == []


def test_report_json_matches_the_database(grid_db: tuple[Path, str, Any]) -> None:
    import json

    db, group, _ = grid_db
    result = _report(db, group, "--format", "json")
    assert result.exit_code == 0, result.output
    records = json.loads(result.stdout)  # nothing else on stdout: the figure line is on stderr
    assert "figure" in result.stderr
    scores = _final_scores(db, group)
    assert {(r["env_id"], r["algo"]) for r in records} == set(scores)
    for r in records:
        values = scores[(r["env_id"], r["algo"])]
        assert r["seeds"] == len(values) == 2
        assert r["final_mean"] == pytest.approx(sum(values) / len(values))
        # two seeds: no interval, for the mean or for P(multi > method)
        assert (r["ci_low"], r["ci_high"], r["ci_quality"]) == (None, None, "none")
        if r["algo"] != "multi":
            assert r["p_improvement"] == pytest.approx(
                probability_of_improvement(scores[(r["env_id"], "multi")], values)
            )
            assert (r["p_ci_low"], r["p_ci_quality"]) == (None, "none")


def test_the_agent_steps_view_compares_every_run_at_multi_s_experience_per_agent(
    grid_db: tuple[Path, str, Any],
) -> None:
    import json

    db, group, _ = grid_db
    result = _report(db, group, "--format", "json", "--x", "agent_steps")
    assert result.exit_code == 0, result.output
    records = json.loads(result.stdout)
    with connected(db) as con:
        curves = con.execute(
            "select r.env_id, r.algo, r.id, 1.0 * e.env_steps / r.agents, e.mean_return "
            "from runs r join evaluations e on e.run_id = r.id where r.group_name = ? "
            "order by r.id, e.idx",
            (group,),
        ).fetchall()
    ends: dict[str, dict[int, float]] = {}
    for env, _, run_id, x, _ in curves:
        ends.setdefault(env, {})[run_id] = x
    # each agent's own experience: multi's 3 agents share the 600 env steps, 200 each,
    # on InvertedPendulum too (its loop counter, where agents wait, would say more)
    assert min(ends["Pendulum-v1"].values()) == min(ends["InvertedPendulum-v5"].values()) == 200
    assert {r["x"] for r in records} == {"agent_steps"}
    for r in records:
        at = min(ends[r["env_id"]].values())
        runs: dict[int, list[tuple[float, float]]] = {}
        for env, algo, run_id, x, y in curves:
            if (env, algo) == (r["env_id"], r["algo"]):
                runs.setdefault(run_id, []).append((x, y))
        # each run's last evaluation at or before the point
        there = [[y for x, y in points if x <= at][-1] for points in runs.values()]
        assert r["at"] == at and r["final_mean"] == pytest.approx(sum(there) / len(there)), r


def test_a_point_outside_some_run_s_evaluations_is_refused(
    grid_db: tuple[Path, str, Any],
) -> None:
    db, group, _ = grid_db
    late = _report(db, group, "--x", "agent_steps", "--at", "600")
    assert late.exit_code == 1
    assert "--at 600 is past the last evaluation of some" in late.stderr, late.stderr
    assert "give at most" in late.stderr and late.stderr.count("\n") == 1
    early = _report(db, group, "--at", "100")  # multi's first Pendulum evaluation is at 600
    assert early.exit_code == 1
    assert "--at 100 is before the first evaluation of some" in early.stderr
    assert early.stderr.count("\n") == 1


def test_the_grid_s_own_report_is_on_the_clock_it_is_given(tmp_path: Path) -> None:
    db = tmp_path / "clock.db"
    grid = [*SMALL, "--steps", "1200", "--group", "clock", "--db", str(db)]
    result = runner.invoke(
        app,
        [
            "compare",
            *grid,
            "--x",
            "agent_steps",
            "--format",
            "json",
            "--out",
            str(tmp_path / "c.png"),
        ],
    )
    assert result.exit_code == 0, result.output
    records = json.loads(result.stdout)
    # multi's 3 agents take 400 steps each of the 1,200: where both runs are compared
    assert {(r["x"], r["at"]) for r in records} == {("agent_steps", 400.0)}


def test_runs_whose_evaluations_share_no_stretch_of_the_clock_are_refused(
    tmp_path: Path,
) -> None:
    db = tmp_path / "apart.db"
    grid = [*SMALL, "--group", "apart", "--db", str(db), "--out", str(tmp_path / "a.png")]
    assert runner.invoke(app, ["compare", *grid]).exit_code == 0
    # the 400-step budget cuts multi's first 600-step episode: its only evaluation is at
    # 134 agent steps, before ddpg's first at 200
    result = _report(db, "apart", "--x", "agent_steps")
    assert result.exit_code == 1
    assert "the Pendulum-v1 runs' evaluations share no stretch of agent steps" in result.stderr
    assert "compare on another clock (--x)" in result.stderr
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.output


def test_a_resume_with_other_settings_is_refused_and_trains_nothing(tmp_path: Path) -> None:
    db = tmp_path / "grid.db"
    grid = [*SMALL, "--group", "g", "--db", str(db), "--out", str(tmp_path / "g.png")]
    assert runner.invoke(app, ["compare", *grid]).exit_code == 0
    before = _statuses(str(db), "g")
    other = runner.invoke(app, ["compare", *grid, "--resume", "--set", "hidden=16"])
    assert other.exit_code == 1
    said = " ".join(other.stderr.split())
    assert "group 'g' has 2 run(s) that are no cell of this grid" in said
    assert "hidden 32 (the cell's 16)" in said and "pick another --group" in said
    assert _statuses(str(db), "g") == before  # nothing trained, nothing marked
    same = runner.invoke(app, ["compare", *grid, "--resume"])  # as it started: all kept
    assert same.exit_code == 0, same.output
    assert "2 kept, 0 resumed" in " ".join(same.stderr.split())
    assert "finished in" not in same.stderr  # nothing to train: no empty progress table
    assert _statuses(str(db), "g") == before


def test_a_pool_is_full_at_its_size_and_hands_back_each_worker_that_ended(
    tmp_path: Path,
) -> None:
    from mddpg_cli.database import database_url
    from mddpg_cli.store import Store

    db = database_url(str(tmp_path / "pool.db"))
    Store(db)  # the schema, before the workers
    tiny = {"hidden": 16, "batch_size": 8, "learning_starts": 100, "eval_every": 0}
    jobs = grid.build_grid(["Pendulum-v1"], ["ddpg"], 2, 200, {**tiny, "eval_episodes": 1})
    pool = grid.Pool(1)
    first = pool.start(jobs[:1], db, "pool")
    assert pool.full and pool.workers == [first]
    first.wait()  # until its pack has trained
    assert pool.ended() == [(first, 0)] and not pool.full and pool.workers == []
    assert pool.ended() == []  # each ended worker is handed back once
    assert _statuses(db, "pool") == [("ddpg", "finished", 200)]


def test_report_csv_has_one_row_per_env_and_method(grid_db: tuple[Path, str, Any]) -> None:
    import csv
    import io

    db, group, _ = grid_db
    result = _report(db, group, "--format", "csv")
    assert result.exit_code == 0, result.output
    read = list(csv.DictReader(io.StringIO(result.stdout)))
    assert len(read) == 6 and {r["algo"] for r in read} == {"ddpg", "ddpg-param", "multi"}
    assert all(r["ci_low"] == "" for r in read)


def test_report_below_3_seeds_prints_no_interval_and_says_why(
    grid_db: tuple[Path, str, Any],
) -> None:
    db, group, _ = grid_db
    result = _report(db, group)
    assert result.exit_code == 0, result.output
    ci_lines = [line for line in result.stdout.splitlines() if line.startswith("95% CI")]
    assert len(ci_lines) == 2 and all("[" not in line for line in ci_lines)
    assert "no CI: fewer than 3 seeds" in " ".join(result.stdout.split())
    assert "*" not in result.stdout


def test_report_with_3_seeds_marks_its_intervals_rough(tmp_path: Path) -> None:
    import json

    db = tmp_path / "runs.db"
    three = [*SMALL, "--seeds", "3", "--steps", "300", "--group", "three", "--db", str(db)]
    result = runner.invoke(app, ["compare", *three, "--out", str(tmp_path / "three.png")])
    assert result.exit_code == 0, result.output
    (ci_line,) = [line for line in result.stdout.splitlines() if line.startswith("95% CI")]
    assert ci_line.count("]*") == 2, ci_line  # ddpg and multi, each marked
    legend = " ".join(result.stdout.split())
    assert "* 3 or 4 seeds: a rough interval" in legend and "no CI:" not in legend
    records = json.loads(_report(db, "three", "--format", "json").stdout)
    for r in records:
        assert r["seeds"] == 3 and r["ci_quality"] == "rough"
        assert r["ci_low"] <= r["final_mean"] <= r["ci_high"]
    (ddpg,) = [r for r in records if r["algo"] == "ddpg"]
    assert ddpg["p_ci_quality"] == "rough" and ddpg["p_ci_low"] <= ddpg["p_improvement"]


def test_json_and_csv_end_with_the_aggregate_over_envs(tmp_path: Path) -> None:
    import csv
    import io

    import numpy as np

    from mddpg_cli.settings import score_range
    from mddpg_cli.stats import aggregate_iqm, normalized

    db = tmp_path / "runs.db"
    algos = ("ddpg", "multi")
    grid = [*GRID_ARGS, "--algos", ",".join(algos), "--seeds", "3", "--group", "two"]
    grid += ["--db", str(db)]
    result = runner.invoke(app, ["compare", *grid, "--out", str(tmp_path / "two.png")])
    assert result.exit_code == 0, result.output
    records = json.loads(_report(db, "two", "--format", "json").stdout)
    envs = ("Pendulum-v1", "InvertedPendulum-v5")
    *per_env, ddpg, multi = records  # every env's rows, then the aggregate's
    assert {(r["env_id"], r["algo"]) for r in per_env} == {(e, a) for e in envs for a in algos}
    assert ddpg["env_id"] == multi["env_id"] == "aggregate"
    scores = _final_scores(db, "two")
    normal = [normalized(np.array(scores[(env, "ddpg")]), *score_range(env)) for env in envs]  # type: ignore[misc]
    assert (ddpg["algo"], ddpg["x"], ddpg["envs"], ddpg["runs"]) == ("ddpg", "env_steps", 2, 6)
    assert ddpg["iqm"] == pytest.approx(aggregate_iqm(normal)[0])
    assert ddpg["iqm_low"] <= ddpg["iqm"] <= ddpg["iqm_high"]
    p = [probability_of_improvement(scores[(e, "multi")], scores[(e, "ddpg")]) for e in envs]
    assert ddpg["p_improvement"] == pytest.approx(np.mean(p))
    assert ddpg["p_low"] <= ddpg["p_improvement"] <= ddpg["p_high"]
    assert multi["algo"] == "multi" and multi["p_improvement"] is None
    rows = list(csv.DictReader(io.StringIO(_report(db, "two", "--format", "csv").stdout)))
    assert [r["env_id"] for r in rows] == [r["env_id"] for r in records]
    assert float(rows[-2]["iqm"]) == pytest.approx(ddpg["iqm"]) and rows[-2]["final_mean"] == ""
    assert rows[0]["envs"] == ""  # a per-env row has no aggregate fields


def test_intervals_are_marked_below_5_seeds_and_plain_from_5() -> None:
    from mddpg_cli.report import interval_cell
    from mddpg_cli.stats import interval_quality

    assert [interval_quality(n) for n in (1, 2, 3, 4, 5, 20)] == [
        "none",
        "none",
        "rough",
        "rough",
        "ok",
        "ok",
    ]
    assert interval_cell(1.0, 2.0, interval_quality(2)) == "no CI"
    assert interval_cell(1.0, 2.0, interval_quality(4)) == "[1.0, 2.0]*"
    assert interval_cell(1.0, 2.0, interval_quality(5)) == "[1.0, 2.0]"


def test_report_table_fits_80_columns_of_a_real_terminal(grid_db: tuple[Path, str, Any]) -> None:
    from tests.terminal import in_terminal

    db, group, _ = grid_db
    out = str(db.parent / "pty.png")
    code, lines = in_terminal(
        ["compare", "--report", "--group", group, "--db", str(db), "--out", out]
    )
    screen = "\n".join(lines)
    assert code == 0, screen
    assert max(len(line) for line in lines) <= 80, screen
    assert "…" not in screen and "P(multi > method)" in screen


@pytest.mark.parametrize("width", [60, 80, 120])
def test_the_live_progress_table_fits_the_terminal_and_never_cuts_an_env_id(
    grid_db: tuple[Path, str, Any], width: int
) -> None:
    from rich.console import Console

    from mddpg_cli.commands.grid_run import progress_table
    from mddpg_cli.store import Store

    db, group, _ = grid_db
    console = Console(width=width, record=True, file=open(os.devnull, "w"))  # noqa: SIM115
    console.print(progress_table(Store(str(db), create=False), group, 14, console))
    text = console.export_text()
    assert "InvertedPendulum-v5" in text and "Pendulum-v1" in text and "…" not in text
    assert "2 waiting" in text and max(len(line) for line in text.splitlines()) <= width


def test_the_progress_table_names_a_run_by_its_study_method(grid_db: tuple[Path, str, Any]) -> None:
    from rich.console import Console

    from mddpg_cli.commands.grid_run import progress_table
    from mddpg_cli.store import Store

    db, group, _ = grid_db
    console = Console(width=120, record=True, file=open(os.devnull, "w"))  # noqa: SIM115
    methods = {"Pendulum-v1 multi seed 0": "multi-n9"}  # a study's name for that cell
    console.print(progress_table(Store(str(db), create=False), group, 12, console, methods))
    lines = console.export_text().splitlines()
    assert any("method" in line.split() for line in lines[:4])  # the column's header
    (row,) = [line for line in lines if "multi-n9" in line]
    assert "Pendulum-v1" in row and " 0 " in row


@pytest.mark.parametrize(("load", "share"), [(0.0, None), (2.0, "50%"), (1.0, "67%")])
def test_the_estimate_says_what_a_busy_machine_would_make_of_it(
    monkeypatch: pytest.MonkeyPatch, load: float, share: str | None
) -> None:
    monkeypatch.setattr(os, "getloadavg", lambda: (load, 0.0, 0.0))
    monkeypatch.setattr(grid_run, "cores", lambda: 2)
    found = cost.Estimate([1800.0, 1800.0], 1800.0, {"Pendulum-v1": "rates measured"})
    line = grid_run.estimate_line(found, workers=2, packs=2)
    assert line.startswith("estimate: about 30 min for 2 pack(s), 2 at once")
    if share is None:
        assert "busy" not in line
    else:  # 2 packs and the other work's load share the 2 cores
        minutes = round(30 / (int(share[:-1]) / 100))
        assert f"(load {load:.1f} on 2 cores)" in line
        assert f"each of the 2 pack(s) at once gets about {share} of a core" in line
        assert f"about {minutes} min at that share" in line
