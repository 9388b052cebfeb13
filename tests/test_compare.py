"""`mddpg compare`: a real grid in worker processes into one SQLite file, and its report."""

from __future__ import annotations

import sqlite3
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from mddpg_cli.cli import app
from mddpg_cli.stats import iqm, mean_ci, probability_of_improvement
from tests.conftest import GRID_ARGS

runner = CliRunner()


def test_every_run_of_the_grid_completes_into_one_file(grid_db: tuple[Path, str, Any]) -> None:
    db, group, result = grid_db
    with sqlite3.connect(db) as con:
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


def test_a_used_group_name_is_refused(grid_db: tuple[Path, str, Any]) -> None:
    db, group, _ = grid_db
    result = runner.invoke(app, ["compare", *GRID_ARGS, "--group", group, "--db", str(db)])
    assert result.exit_code == 1 and "already has runs" in result.stderr


BAD = [
    (["--jobs", "0"], "--jobs must be at least 1"),
    (["--seeds", "0"], "--seeds must be at least 1"),
    (["--steps", "-1"], "--steps must be greater than 0"),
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
    (["--report", "--group", "missing"], "no runs in group 'missing'"),
    (["--out", "fig.jpeg"], "unknown suffix"),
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
    if db.exists():
        with sqlite3.connect(db) as con:
            assert con.execute("select count(*) from runs").fetchone() == (0,)


def test_statistics_follow_their_definitions() -> None:
    assert probability_of_improvement([3.0, 4.0], [1.0, 2.0]) == 1.0
    assert probability_of_improvement([1.0, 2.0], [3.0, 4.0]) == 0.0
    assert probability_of_improvement([1.0, 3.0], [2.0, 2.0]) == 0.5
    assert probability_of_improvement([2.0], [2.0]) == 0.5  # ties count half
    assert iqm([0.0, 1.0, 2.0, 3.0, 100.0, -100.0, 1.5, 2.5]) == pytest.approx(1.75)
    low, high = mean_ci([1.0, 2.0, 3.0, 4.0, 5.0])
    assert 1.0 <= low < 3.0 < high <= 5.0
    assert mean_ci([7.0]) == (7.0, 7.0)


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
