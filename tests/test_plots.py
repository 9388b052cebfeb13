"""`mddpg plot` and `mddpg export` on a real grid's database; figures checked by their pixels."""

from __future__ import annotations

import sqlite3
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
from matplotlib import image
from typer.testing import CliRunner

from mddpg_cli.cli import app
from mddpg_cli.plots import METHODS, smooth

runner = CliRunner()


def _pixels(path: Path) -> np.ndarray:
    return image.imread(path)[..., :3]  # [H, W, 3] floats in [0, 1]


def _has_colour(pixels: np.ndarray, hex_colour: str, tolerance: float = 0.04) -> bool:
    rgb = np.array([int(hex_colour[i : i + 2], 16) / 255 for i in (1, 3, 5)])
    return bool((np.abs(pixels - rgb).max(axis=-1) < tolerance).sum() > 200)


def test_group_figure_has_a_panel_per_env_and_a_line_per_method(
    grid_db: tuple[Path, str, Any], tmp_path: Path
) -> None:
    db, group, _ = grid_db
    out = tmp_path / "fig.png"
    result = runner.invoke(app, ["plot", "--group", group, "--db", str(db), "--out", str(out)])
    assert result.exit_code == 0, result.output
    pixels = _pixels(out)
    height, width = pixels.shape[:2]
    assert width > 1.5 * height  # two panels side by side
    assert (pixels < 0.95).any(axis=-1).mean() > 0.03  # not blank
    for colour, _ in METHODS.values():
        assert _has_colour(pixels, colour), colour
    left, right = pixels[:, : width // 2], pixels[:, width // 2 :]
    assert _has_colour(left, METHODS["multi"][0]) and _has_colour(right, METHODS["multi"][0])


@pytest.mark.parametrize("y", ["train", "sigma", "distance", "critic_loss", "actor_loss"])
@pytest.mark.parametrize("suffix", [".png", ".svg", ".pdf"])
def test_every_series_plots_to_every_format(
    grid_db: tuple[Path, str, Any], tmp_path: Path, y: str, suffix: str
) -> None:
    db, _, _ = grid_db
    out = tmp_path / f"fig{suffix}"
    result = runner.invoke(
        app,
        [
            "plot",
            "--env",
            "Pendulum-v1",
            "--db",
            str(db),
            "--out",
            str(out),
            "--y",
            y,
            "--x",
            "agent_steps",
            "--smooth",
            "3",
        ],
    )
    assert result.exit_code == 0, result.output
    assert out.stat().st_size > 5_000
    head = out.read_bytes()[:8]
    assert head.startswith({".png": b"\x89PNG", ".svg": b"<?xml", ".pdf": b"%PDF"}[suffix])


def test_a_single_multi_run_draws_every_agent_as_a_thin_line(
    grid_db: tuple[Path, str, Any], tmp_path: Path
) -> None:
    db, _, _ = grid_db
    with sqlite3.connect(db) as con:
        (run_id,) = con.execute(
            "select id from runs where algo = 'multi' order by episodes desc limit 1"
        ).fetchone()
    out = tmp_path / "one.png"
    result = runner.invoke(
        app, ["plot", str(run_id), "--db", str(db), "--out", str(out), "--y", "train"]
    )
    assert result.exit_code == 0, result.output
    pixels = _pixels(out)
    assert _has_colour(pixels, METHODS["multi"][0])
    assert _has_colour(pixels, "#444444", tolerance=0.25)  # the per-agent lines


def test_smoothing_is_a_trailing_moving_average() -> None:
    np.testing.assert_allclose(smooth(np.array([0.0, 2.0, 4.0, 6.0]), 2), [0.0, 1.0, 3.0, 5.0])
    np.testing.assert_allclose(smooth(np.array([1.0, 5.0]), 1), [1.0, 5.0])


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--out", "x.jpg", "1"], "unknown suffix"),
        (["--out", "/no/such/dir/x.png", "1"], "does not exist"),
        (["999"], "no run with id 999"),
        (["--group", "nope"], "no runs match group 'nope'"),
        ([], "choose runs one way"),
        (["1", "--group", "tiny"], "choose runs one way"),
        (["--algo", "ddpg"], "choose runs one way"),
        (["1", "--smooth", "0"], "--smooth must be at least 1"),
    ],
)
def test_bad_plot_input_is_one_line(
    grid_db: tuple[Path, str, Any], tmp_path: Path, args: list[str], message: str
) -> None:
    db, _, _ = grid_db
    before = db.stat().st_size, sqlite3.connect(db).execute("select count(*) from runs").fetchone()
    result = runner.invoke(app, ["plot", "--db", str(db), *args])
    assert result.exit_code == 1, result.output
    assert message in result.stderr and result.stderr.count("\n") == 1, result.stderr
    assert sqlite3.connect(db).execute("select count(*) from runs").fetchone() == before[1]


@pytest.mark.parametrize("table", ["runs", "episodes", "agents", "evals"])
@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_export_round_trips_through_pandas(
    grid_db: tuple[Path, str, Any], tmp_path: Path, table: str, suffix: str
) -> None:
    db, group, _ = grid_db
    out = tmp_path / f"{table}{suffix}"
    result = runner.invoke(
        app, ["export", "--group", group, "--table", table, "--out", str(out), "--db", str(db)]
    )
    assert result.exit_code == 0, result.output
    frame = pd.read_csv(out) if suffix == ".csv" else pd.read_parquet(out)
    sql_table = {"agents": "agent_episodes", "evals": "evaluations"}.get(table, table)
    with sqlite3.connect(db) as con:
        expected = pd.read_sql(f"select * from {sql_table}", con)
    assert len(frame) == len(expected) > 0
    numeric = "mean_return" if table == "evals" else "env_steps"
    if numeric in frame:
        np.testing.assert_allclose(
            np.sort(frame[numeric].to_numpy(float)), np.sort(expected[numeric].to_numpy(float))
        )


def test_export_refuses_an_unknown_suffix(grid_db: tuple[Path, str, Any]) -> None:
    db, group, _ = grid_db
    result = runner.invoke(app, ["export", "--group", group, "--out", "x.xlsx", "--db", str(db)])
    assert result.exit_code == 1 and "unknown suffix" in result.stderr


@pytest.mark.parametrize("table", ["episodes", "agents", "evals"])
def test_export_rows_name_their_run(
    grid_db: tuple[Path, str, Any], tmp_path: Path, table: str
) -> None:
    db, group, _ = grid_db
    out = tmp_path / f"{table}.csv"
    result = runner.invoke(
        app, ["export", "--group", group, "--table", table, "--out", str(out), "--db", str(db)]
    )
    assert result.exit_code == 0, result.output
    frame = pd.read_csv(out, keep_default_na=False)
    with sqlite3.connect(db) as con:
        runs = pd.read_sql("select id, env_id, algo, seed, group_name, name from runs", con)
    identity = frame[["run_id", "env_id", "algo", "seed", "group_name", "name"]].drop_duplicates()
    expected = runs.rename(columns={"id": "run_id"}).fillna("")
    merged = identity.merge(expected, on="run_id", suffixes=("", "_db"))
    assert len(merged) == len(identity) == 12
    for column in ("env_id", "algo", "seed", "group_name", "name"):
        assert (merged[column].astype(str) == merged[f"{column}_db"].astype(str)).all(), column


def test_export_to_stdout_writes_the_same_csv_as_a_file(
    grid_db: tuple[Path, str, Any], tmp_path: Path
) -> None:
    import io

    db, group, _ = grid_db
    out = tmp_path / "evals.csv"
    args = ["export", "--group", group, "--table", "evals", "--db", str(db)]
    to_file = runner.invoke(app, [*args, "--out", str(out)])
    to_stdout = runner.invoke(app, [*args, "--out", "-"])
    assert to_file.exit_code == 0 and to_stdout.exit_code == 0, to_stdout.output
    pd.testing.assert_frame_equal(pd.read_csv(io.StringIO(to_stdout.stdout)), pd.read_csv(out))
    assert "rows" in to_stdout.stderr and not Path("-").exists()
