"""`mddpg plot` and `mddpg export` on a real grid's database; figures checked by their pixels."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
from matplotlib import image
from matplotlib.figure import Figure
from matplotlib.transforms import Bbox
from typer.testing import CliRunner

from mddpg_cli import curves, plots, stats
from mddpg_cli.cli import app
from mddpg_cli.curves import METHODS, smooth
from mddpg_cli.plots import COLOURS, DELTA_COLOUR, THRESHOLD_COLOUR
from mddpg_cli.report import compare_runs
from mddpg_cli.settings import threshold
from mddpg_cli.store import RunFilter, Store
from tests.conftest import TINY_CLI, connected

runner = CliRunner()


def _pixels(path: Path) -> np.ndarray:
    return image.imread(path)[..., :3]  # [H, W, 3] floats in [0, 1]


def _crop(pixels: np.ndarray, box: Bbox) -> np.ndarray:
    """The part of a saved figure's pixels inside `box` (figure-fraction coordinates)."""
    height, width = pixels.shape[:2]
    top, bottom = int((1 - box.y1) * height), int((1 - box.y0) * height)
    return pixels[top:bottom, int(box.x0 * width) : int(box.x1 * width)]


def _colour_count(pixels: np.ndarray, hex_colour: str, tolerance: float = 0.04) -> int:
    rgb = np.array([int(hex_colour[i : i + 2], 16) / 255 for i in (1, 3, 5)])
    return int((np.abs(pixels - rgb).max(axis=-1) < tolerance).sum())


def _has_colour(pixels: np.ndarray, hex_colour: str, tolerance: float = 0.04) -> bool:
    return _colour_count(pixels, hex_colour, tolerance) > 200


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
    for colour in COLOURS.values():
        assert _has_colour(pixels, colour), colour
    left, right = pixels[:, : width // 2], pixels[:, width // 2 :]
    assert _has_colour(left, COLOURS["multi"]) and _has_colour(right, COLOURS["multi"])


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
    with connected(db) as con:
        (run_id,) = con.execute(
            "select id from runs where algo = 'multi' order by episodes desc limit 1"
        ).fetchone()
    out = tmp_path / "one.png"
    result = runner.invoke(
        app, ["plot", str(run_id), "--db", str(db), "--out", str(out), "--y", "train"]
    )
    assert result.exit_code == 0, result.output
    pixels = _pixels(out)
    assert _has_colour(pixels, COLOURS["multi"])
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
    with connected(db) as con:
        before = db.stat().st_size, con.execute("select count(*) from runs").fetchone()
    result = runner.invoke(app, ["plot", "--db", str(db), *args])
    assert result.exit_code == 1, result.output
    assert message in result.stderr and result.stderr.count("\n") == 1, result.stderr
    with connected(db) as con:
        assert con.execute("select count(*) from runs").fetchone() == before[1]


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
    with connected(db) as con:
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


# ------------------------------------------------- lines that do not mislead
@pytest.fixture(scope="module")
def settings_db(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, int]]:
    """Tiny real ddpg runs on Pendulum-v1: three seeds at ou_sigma 0.2, one at 0.5 with the
    same seed as the first, and a short run (one evaluation, at 200 steps) at 0.2."""
    db = tmp_path_factory.mktemp("settings") / "runs.db"
    runs = {
        "a": ["--seed", "0", "--ou-sigma", "0.2", "--steps", "600", "--eval-every", "200"],
        "b": ["--seed", "0", "--ou-sigma", "0.5", "--steps", "600", "--eval-every", "200"],
        "c": ["--seed", "1", "--ou-sigma", "0.2", "--steps", "600", "--eval-every", "200"],
        "d": ["--seed", "3", "--ou-sigma", "0.2", "--steps", "600", "--eval-every", "200"],
        "short": ["--seed", "2", "--ou-sigma", "0.2", "--steps", "200", "--eval-every", "0"],
    }
    ids = {}
    for name, args in runs.items():
        result = runner.invoke(
            app,
            ["train", "--db", str(db), *TINY_CLI, "--algo", "ddpg", "--env", "Pendulum-v1", *args],
        )
        assert result.exit_code == 0, result.output
        ids[name] = int(result.stdout.split("run ")[1].split()[0])
    return db, ids


def _evals(db: Path, run_id: int, x: str = "env_steps") -> tuple[np.ndarray, np.ndarray]:
    """A run's evaluations straight from SQL: x (env_steps or wall_s) and mean return."""
    with connected(db) as con:
        rows = con.execute(
            f"select {x}, mean_return from evaluations where run_id = ? order by idx",
            (run_id,),
        ).fetchall()
    return np.array([r[0] for r in rows], float), np.array([r[1] for r in rows], float)


def _figure(
    db: Path, ids: list[int], out: Path, y: str = "eval", title: str | None = None
) -> Figure:
    fig = plots.draw(curves.lines(Store(str(db)), ids, y=y), y=y, title=title)
    plots.write(fig, out)
    return fig


def test_same_seed_runs_with_different_ou_sigma_are_two_lines(
    settings_db: tuple[Path, dict[str, int]],
) -> None:
    db, ids = settings_db
    lines = curves.lines(Store(str(db)), [ids["a"], ids["b"]])
    assert [line.label for line in lines] == [
        "DDPG (OU action noise), ou_sigma=0.2",
        "DDPG (OU action noise), ou_sigma=0.5",
    ]
    assert [line.run_ids for line in lines] == [(ids["a"],), (ids["b"],)]
    for line, run in zip(lines, ["a", "b"], strict=True):
        x, mean = _evals(db, ids[run])
        np.testing.assert_array_equal(line.x, x)
        np.testing.assert_allclose(line.mean, mean)  # each run its own line, not averaged


def test_lines_of_one_method_differ_in_style_and_the_legend_names_them(
    settings_db: tuple[Path, dict[str, int]], tmp_path: Path
) -> None:
    db, ids = settings_db
    both = _figure(db, [ids["a"], ids["b"]], tmp_path / "both.png")
    one = _figure(db, [ids["a"]], tmp_path / "one.png")
    drawn = [
        ln
        for ln in both.axes[0].get_lines()
        if ln.get_linestyle() != "None" and ln.get_color() != THRESHOLD_COLOUR
    ]
    assert {ln.get_color() for ln in drawn} == {COLOURS["ddpg"]}
    assert len({ln.get_linestyle() for ln in drawn}) == 2
    texts = [t.get_text() for t in both.legends[0].get_texts()]
    assert any("ou_sigma=0.2" in t for t in texts) and any("ou_sigma=0.5" in t for t in texts)
    # Two lines draw clearly more of the method's colour inside the panel than one.
    blue = COLOURS["ddpg"]
    panel_both = _crop(_pixels(tmp_path / "both.png"), both.axes[0].get_position())
    panel_one = _crop(_pixels(tmp_path / "one.png"), one.axes[0].get_position())
    assert _colour_count(panel_both, blue) > 1.3 * _colour_count(panel_one, blue) > 0


def test_the_cli_plots_same_seed_runs_as_two_lines(
    settings_db: tuple[Path, dict[str, int]], tmp_path: Path
) -> None:
    db, ids = settings_db
    out = tmp_path / "fig.png"
    result = runner.invoke(
        app, ["plot", str(ids["a"]), str(ids["b"]), "--db", str(db), "--out", str(out)]
    )
    assert result.exit_code == 0, result.output
    assert result.stdout.strip() == str(out) and f"writing figure {out}" in result.stderr
    assert _has_colour(_pixels(out), COLOURS["ddpg"])


def test_by_chooses_the_keys_and_labels_lines_by_them(
    settings_db: tuple[Path, dict[str, int]],
) -> None:
    db, ids = settings_db
    chosen = [ids["a"], ids["b"], ids["c"]]
    lines = curves.lines(Store(str(db)), chosen, by=curves.grouping_keys(["ou_sigma,hidden"]))
    assert [line.label for line in lines] == [
        "DDPG (OU action noise), ou_sigma=0.2, hidden=32",
        "DDPG (OU action noise), ou_sigma=0.5, hidden=32",
    ]
    assert [line.run_ids for line in lines] == [(ids["a"], ids["c"]), (ids["b"],)]


def test_by_that_would_average_different_settings_is_refused(
    settings_db: tuple[Path, dict[str, int]], tmp_path: Path
) -> None:
    db, ids = settings_db
    out = tmp_path / "fig.png"
    result = runner.invoke(
        app,
        [
            "plot",
            str(ids["a"]),
            str(ids["b"]),
            "--by",
            "hidden",
            "--db",
            str(db),
            "--out",
            str(out),
        ],
    )
    assert result.exit_code == 1, result.output
    assert "differ in ou_sigma" in result.stderr and "--by ou_sigma" in result.stderr
    assert result.stderr.count("\n") == 1 and not out.exists()


@pytest.mark.parametrize(
    ("by", "message"), [("sigma", "--by 'sigma' is not a setting"), ("env", "--by env")]
)
def test_by_an_unknown_or_fixed_key_is_one_line(
    settings_db: tuple[Path, dict[str, int]], by: str, message: str
) -> None:
    db, ids = settings_db
    result = runner.invoke(app, ["plot", str(ids["a"]), "--by", by, "--db", str(db)])
    assert result.exit_code == 1, result.output
    assert message in result.stderr and result.stderr.count("\n") == 1, result.stderr


def test_a_short_run_never_extends_its_line(settings_db: tuple[Path, dict[str, int]]) -> None:
    db, ids = settings_db
    (line,) = curves.lines(Store(str(db)), [ids["a"], ids["c"], ids["short"]])
    assert line.run_ids == tuple(sorted([ids["a"], ids["c"], ids["short"]]))
    (short_x,), (short_y,) = _evals(db, ids["short"])
    (xa, ya), (xc, yc) = _evals(db, ids["a"]), _evals(db, ids["c"])
    np.testing.assert_array_equal(xa, xc)
    np.testing.assert_array_equal(line.x, xa)  # the short run adds no x of its own
    at_short = line.x == short_x
    np.testing.assert_array_equal(line.runs, np.where(at_short, 3, 2))
    expected = np.where(at_short, (ya + yc + short_y) / 3, (ya + yc) / 2)
    np.testing.assert_allclose(line.mean, expected)
    # a band only where 3 runs have data: two seeds' bootstrap is no 95% interval
    assert line.low is not None and line.high is not None
    assert not np.isnan(line.low[at_short]).any() and np.isnan(line.low[~at_short]).all()


def test_the_band_at_each_point_is_the_interval_of_the_runs_with_data_there() -> None:
    x = np.arange(0.0, 1000.0, 100.0)
    rng = np.random.default_rng(0)
    per_run = [(x, rng.normal(size=x.size)) for _ in range(3)] + [(x[:5], rng.normal(size=5))]
    grid, _, runs, low, high = curves._mean_over_runs(per_run)
    assert low is not None and high is not None
    for i, at in enumerate(grid):
        there = [np.interp(at, rx, ry) for rx, ry in per_run if rx[0] <= at <= rx[-1]]
        assert runs[i] == len(there) in (3, 4)
        assert (low[i], high[i]) == pytest.approx(stats.mean_ci(there), rel=1e-12)


def test_a_line_s_band_is_the_compare_table_s_interval_where_the_table_compares(
    settings_db: tuple[Path, dict[str, int]],
) -> None:
    db, ids = settings_db
    store = Store(str(db))
    chosen = [ids["a"], ids["c"], ids["d"]]
    (record,) = compare_runs(store, "sigma 0.2", dict.fromkeys(chosen, "ddpg")).records
    (line,) = curves.lines(store, chosen)
    assert line.low is not None and line.high is not None
    (at,) = np.flatnonzero(line.x == record["at"])
    assert line.runs[at] == record["seeds"] == 3
    assert line.mean[at] == pytest.approx(record["final_mean"], rel=1e-12)
    band = (line.low[at], line.high[at])
    assert band == pytest.approx((record["ci_low"], record["ci_high"]), rel=1e-12)


def test_plots_draws_what_it_is_given_and_reads_no_store_or_settings_file() -> None:
    import ast

    tree = ast.parse(Path(plots.__file__).read_text())
    imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    imported |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    readers = {"mddpg_cli.store", "mddpg_cli.database", "mddpg_cli.models", "mddpg_cli.settings"}
    assert "mddpg_cli.curves" in imported and not imported & readers


def test_a_run_stops_counting_after_its_last_evaluation_on_any_clock(
    settings_db: tuple[Path, dict[str, int]], tmp_path: Path
) -> None:
    source, ids = settings_db
    db = tmp_path / "runs.db"
    with connected(source) as src, connected(db) as dst:
        src.backup(dst)
    wall_a, returns_a = _evals(db, ids["a"], "wall_s")
    # The short run's only evaluation between run a's first and last ones on the wall
    # clock, by construction (a loaded machine can make a short run's seconds anything).
    wall_short = float(wall_a[0] + wall_a[-1]) / 2
    with connected(db) as con:
        con.execute(
            "update evaluations set wall_s = ? where run_id = ?", (wall_short, ids["short"])
        )
    (line,) = curves.lines(Store(str(db)), [ids["a"], ids["short"]], x="wall")
    past = line.x > wall_short
    assert past.any() and line.x.max() == wall_a[-1]
    np.testing.assert_array_equal(line.runs[past], 1)
    np.testing.assert_allclose(line.mean[past], np.interp(line.x[past], wall_a, returns_a))


def test_a_run_with_one_evaluation_is_marked(
    settings_db: tuple[Path, dict[str, int]], tmp_path: Path
) -> None:
    db, ids = settings_db
    (line,) = curves.lines(Store(str(db)), [ids["short"]])
    (x,), (y,) = _evals(db, ids["short"])
    assert line.single == ((ids["short"], x, y),)
    fig = _figure(db, [ids["short"]], tmp_path / "one.png")
    texts = [t.get_text() for t in fig.legends[0].get_texts()]
    assert "1 evaluation (a run's only point)" in texts
    markers = [ln for ln in fig.axes[0].get_lines() if ln.get_marker() == "D"]
    assert [(ln.get_xdata()[0], ln.get_ydata()[0]) for ln in markers] == [(x, y)]
    # The marker shows in the panel: enough of the method's colour for a diamond, not a dot.
    panel = _crop(_pixels(tmp_path / "one.png"), fig.axes[0].get_position())
    assert _colour_count(panel, COLOURS["ddpg"], tolerance=0.1) > 40


def test_runs_with_many_evaluations_are_not_marked(
    settings_db: tuple[Path, dict[str, int]], tmp_path: Path
) -> None:
    db, ids = settings_db
    fig = _figure(db, [ids["a"], ids["c"]], tmp_path / "two.png")
    assert not [ln for ln in fig.axes[0].get_lines() if ln.get_marker() == "D"]
    assert not any("1 evaluation" in t.get_text() for t in fig.legends[0].get_texts())


def test_the_figure_has_one_legend_outside_every_panel(
    grid_db: tuple[Path, str, Any], tmp_path: Path
) -> None:
    db, group, _ = grid_db
    store = Store(str(db))
    ids = [r.id for r in store.runs(RunFilter(group=group))]
    out = tmp_path / "fig.png"
    fig = _figure(db, ids, out)
    assert len(fig.legends) == 1
    assert all(ax.get_legend() is None for ax in fig.axes)
    legend = fig.legends[0].get_window_extent().transformed(fig.transFigure.inverted())
    for ax in fig.axes:
        assert not legend.overlaps(ax.get_position()), ax.get_title()
    texts = [t.get_text() for t in fig.legends[0].get_texts()]
    assert sum(METHODS["multi"] in t for t in texts) == 1  # once, not once per panel
    pixels = _crop(_pixels(out), legend)
    for colour in COLOURS.values():
        assert _colour_count(pixels, colour) > 20, colour  # the handles, below the panels


def test_a_long_title_is_wrapped_inside_the_figure(
    grid_db: tuple[Path, str, Any], tmp_path: Path
) -> None:
    db, group, _ = grid_db
    run = Store(str(db)).runs(RunFilter(group=group, env_id="Pendulum-v1"))[0]
    title = "group check256-ou_dt0.01-random_warmup10000-learning_starts10000: evaluation return"
    fig = _figure(db, [run.id], tmp_path / "long.png", title=title)
    shown = fig.get_suptitle()
    assert shown.count("\n") >= 1  # broken at spaces or after hyphens, no character lost
    assert shown.replace("\n", "").replace(" ", "") == title.replace(" ", "")
    assert fig._suptitle is not None  # the Text itself: matplotlib gives only its string
    box = fig._suptitle.get_window_extent().transformed(fig.transFigure.inverted())
    assert 0 <= box.x0 < box.x1 <= 1 and box.y1 <= 1  # inside the figure


def _pendulum_lines(grid_db: tuple[Path, str, Any], y: str = "eval") -> list[curves.Line]:
    """The drawn lines of the grid's Pendulum-v1 runs, one per method."""
    db, group, _ = grid_db
    store = Store(str(db))
    runs = store.runs(RunFilter(group=group, env_id="Pendulum-v1"))
    return curves.lines(store, [r.id for r in runs], y=y)


def test_a_legend_too_wide_for_two_columns_takes_one(
    grid_db: tuple[Path, str, Any], tmp_path: Path
) -> None:
    drawn = _pendulum_lines(grid_db)
    long = [replace(line, label=f"{line.label}, adapt_every=100, a long setting") for line in drawn]
    for all_lines, columns in ((drawn, 2), (long, 1)):
        fig = plots.draw(all_lines)
        (legend,) = fig.legends
        assert legend._ncols == columns  # matplotlib keeps the column count private
        plots.write(fig, tmp_path / "legend.png")
        box = legend.get_window_extent().transformed(fig.transFigure.inverted())
        assert 0 <= box.x0 < box.x1 <= 1  # every label inside the figure


def test_return_panels_draw_the_envs_threshold(
    grid_db: tuple[Path, str, Any], tmp_path: Path
) -> None:
    db, group, _ = grid_db
    ids = [r.id for r in Store(str(db)).runs(RunFilter(group=group)) if r.env_id == "Pendulum-v1"]
    out = tmp_path / "fig.png"
    fig = _figure(db, ids, out)
    level = threshold("Pendulum-v1")
    assert level is not None
    (line,) = [ln for ln in fig.axes[0].get_lines() if ln.get_color() == THRESHOLD_COLOUR]
    assert line.get_linestyle() == "--" and set(line.get_ydata()) == {level}
    assert "return threshold (the env's experiment file)" in [
        t.get_text() for t in fig.legends[0].get_texts()
    ]
    # A dashed red row across the panel: many red pixels in one row.
    panel = _crop(_pixels(out), fig.axes[0].get_position())
    rgb = np.array([int(THRESHOLD_COLOUR[i : i + 2], 16) / 255 for i in (1, 3, 5)])
    red_per_row = (np.abs(panel - rgb).max(axis=-1) < 0.08).sum(axis=1)
    assert red_per_row.max() > 0.4 * panel.shape[1]


def test_other_panels_draw_no_threshold(grid_db: tuple[Path, str, Any], tmp_path: Path) -> None:
    db, group, _ = grid_db
    ids = [r.id for r in Store(str(db)).runs(RunFilter(group=group)) if r.env_id == "Pendulum-v1"]
    out = tmp_path / "fig.png"
    fig = _figure(db, ids, out, y="sigma")
    assert not [ln for ln in fig.axes[0].get_lines() if ln.get_color() == THRESHOLD_COLOUR]
    panel = _crop(_pixels(out), fig.axes[0].get_position())
    assert _colour_count(panel, THRESHOLD_COLOUR, tolerance=0.08) == 0


def test_distance_panels_draw_each_parameter_noise_method_s_delta(
    grid_db: tuple[Path, str, Any],
) -> None:
    drawn = _pendulum_lines(grid_db, y="distance")
    assert {line.algo: line.delta for line in drawn} == {"ddpg-param": 0.2, "multi": 0.2}
    apart = [replace(line, delta=0.1) if line.algo == "multi" else line for line in drawn]
    for all_lines, deltas in ((drawn, {0.2}), (apart, {0.1, 0.2})):
        fig = plots.draw(all_lines, y="distance")
        found = [ln for ln in fig.axes[0].get_lines() if ln.get_color() == DELTA_COLOUR]
        assert {ln.get_ydata()[0] for ln in found} == deltas and len(found) == len(deltas)
        texts = [t.get_text() for t in fig.legends[0].get_texts()]
        assert [t for t in texts if t.startswith("delta = ")] == [
            f"delta = {d:g} (the distance sigma adapts to)" for d in sorted(deltas)
        ]
    fig = plots.draw(_pendulum_lines(grid_db))  # other panels: none
    assert not [ln for ln in fig.axes[0].get_lines() if ln.get_color() == DELTA_COLOUR]


def test_compare_report_says_which_figure_it_writes_and_replaces(
    grid_db: tuple[Path, str, Any], tmp_path: Path
) -> None:
    db, group, _ = grid_db
    out = tmp_path / f"{group}.png"
    args = ["compare", "--report", "--group", group, "--db", str(db), "--out", str(out)]
    first = runner.invoke(app, args)
    assert first.exit_code == 0, first.output
    assert f"writing figure {out}" in first.stderr and "replacing" not in first.stderr
    before = out.stat().st_mtime_ns
    second = runner.invoke(app, args)
    assert second.exit_code == 0, second.output
    assert f"replacing the existing figure {out}" in second.stderr
    assert out.stat().st_mtime_ns >= before and f"figure {out}" in second.stdout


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
    with connected(db) as con:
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


def _many_episodes(db: Path, count: int) -> None:
    """A run with `count` episodes written through the store, as a long run's are: far more
    CSV rows than a pipe holds."""
    from mddpg_cli.config import build_config
    from mddpg_cli.records import EpisodeRecord

    store = Store(str(db))
    config = build_config({"env": "Pendulum-v1", "algo": "ddpg", "steps": 200 * count}).to_dict()
    run_id = store.create_run(config, device="cpu", group="long")
    for k in range(count):
        store.queue_episode(
            run_id,
            EpisodeRecord(k, 200 * (k + 1), 200 * (k + 1), 0.1 * k, 0, None, None, 1.0, -1.0,
                          [-1000.0 + k], [200]),
        )  # fmt: skip
    store.flush_episodes()
    store.finish_run(run_id, "finished")


def test_export_to_a_reader_that_stops_early_ends_quietly(tmp_path: Path) -> None:
    import subprocess
    import sys

    db = tmp_path / "long.db"
    _many_episodes(db, 5000)
    command = [sys.executable, "-m", "mddpg_cli.cli", "export", "--group", "long"]
    command += ["--table", "episodes", "--out", "-", "--db", str(db)]
    # like `mddpg export --out - | head -1`: far more CSV than the pipe holds
    with subprocess.Popen(
        command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    ) as proc:
        assert proc.stdout is not None and proc.stderr is not None
        header = proc.stdout.readline()
        proc.stdout.close()
        errors = proc.stderr.read()
        code = proc.wait()
    assert header.startswith("run_id,") and code == 0
    assert "error" not in errors and "Traceback" not in errors, errors
    from mddpg_cli.store import read_frame

    rows = read_frame(Store(str(db), create=False), "episodes", [1])
    assert len(rows.to_csv()) > 4 * 65536  # the rows would not have fit the pipe


def test_a_short_faint_stretch_gets_one_count_label_and_a_long_one_every_change() -> None:
    x = np.arange(100.0)
    runs = np.full(100, 5)
    runs[:3] = [1, 2, 4]  # the start: each run's first evaluation at its own episode end
    runs[60:] = 3  # two runs end early
    runs[80:] = 2
    marks = plots._count_marks(x, runs, runs < 5)
    assert marks == [(0, "n=1-4"), (60, "n=3"), (80, "n=2")]


def test_an_episode_the_budget_cut_off_is_left_out_of_training_return_curves(
    tmp_path: Path,
) -> None:
    db = tmp_path / "cut.db"
    args = ["train", "--algo", "ddpg", "--env", "Pendulum-v1", "--steps", "500"]
    args += ["--hidden", "16", "--learning-starts", "100", "--eval-every", "500"]
    result = runner.invoke(app, [*args, "--eval-episodes", "1", "--db", str(db)])
    assert result.exit_code == 0, result.output
    store = Store(str(db))
    (run,) = store.runs(RunFilter())
    assert [e.complete for e in store.episodes(run.id)] == [True, True, False]  # 200, 200, 100
    (train,) = curves.lines(store, [run.id], y="train")
    assert train.x.tolist() == [200.0, 400.0]  # the 100-step stub is no return to plot
    (loss,) = curves.lines(store, [run.id], y="critic_loss")
    assert loss.x.tolist() == [200.0, 400.0, 500.0]  # other series keep it


def _study_methods(store: Store, group: str) -> dict[int, str]:
    """The tiny grid read as a study with an ablation: multi seed 1 is `multi-b`."""
    runs = store.runs(RunFilter(group=group))
    return {r.id: "multi-b" if (r.algo, r.seed) == ("multi", 1) else r.algo for r in runs}


def test_a_study_s_lines_are_its_methods_named_by_them_one_legend_entry_each(
    grid_db: tuple[Path, str, Any],
) -> None:
    db, group, _ = grid_db
    store = Store(str(db))
    methods = _study_methods(store, group)
    drawn = curves.lines(store, list(methods), methods=methods)
    order = list(dict.fromkeys(methods.values()))  # a panel's lines: in the order of `methods`
    assert [(line.env_id, line.label) for line in drawn] == [
        (env, name) for env in ("Pendulum-v1", "InvertedPendulum-v5") for name in order
    ]
    assert all(len(line.run_ids) == (1 if line.label.startswith("multi") else 2) for line in drawn)
    styles = plots.family_styles({"ddpg": "ddpg", "ddpg-param": "ddpg-param", "multi": "multi",
                                  "multi-b": "multi"})  # fmt: skip
    fig = plots.draw(drawn, styles=styles)
    texts = [t.get_text() for t in fig.legends[0].get_texts()]
    for name in ("ddpg", "ddpg-param", "multi", "multi-b"):  # once each, over both panels
        assert sum(t.startswith(f"{name} (") for t in texts) == 1, texts


def test_a_family_of_methods_shares_its_algo_s_colour_in_distinct_shades_and_styles() -> None:
    styles = plots.family_styles(
        {"ddpg": "ddpg", "multi": "multi", "multi-noshare": "multi", "multi-n5": "multi"}
    )
    assert styles["ddpg"] == (COLOURS["ddpg"], "-")
    assert styles["multi"] == (COLOURS["multi"], "-")  # the first of its algo: the algo's own
    family = [styles[m] for m in ("multi", "multi-noshare", "multi-n5")]
    assert len({colour for colour, _ in family}) == 3 and len({s for _, s in family}) == 3

    def rgb(colour: str) -> np.ndarray:
        return np.array([int(colour[i : i + 2], 16) for i in (1, 3, 5)], float)

    green = rgb(COLOURS["multi"])
    lighter, darker = rgb(family[1][0]), rgb(family[2][0])  # shades of the same green:
    assert np.allclose((lighter - green) / (255 - green), 0.45, atol=0.01)  # toward white
    assert np.allclose(darker / green, 0.65, atol=0.01)  # toward black


def test_the_band_note_says_there_is_no_band_below_three_seeds() -> None:
    def line(runs: int) -> curves.Line:
        x = np.arange(3.0)
        return curves.Line("Pendulum-v1", "ddpg", "ddpg", (), tuple(range(runs)), x, x,
                           np.full(3, runs), None, None, (), None)  # fmt: skip

    assert plots.band_note([line(1)]) is None  # one run: no mean, no band to speak of
    two = plots.band_note([line(2), line(2)])
    assert two is not None and "no band: fewer than 3" in two and "95%" not in two
    three = plots.band_note([line(2), line(3)])
    assert three is not None and "band: 95% bootstrap CI" in three


def test_plot_without_out_writes_beside_the_database_named_by_group_and_axes(
    grid_db: tuple[Path, str, Any], tmp_path: Path
) -> None:
    db = tmp_path / "here" / "runs.db"
    db.parent.mkdir()
    with connected(grid_db[0]) as source, connected(db) as copy:
        source.backup(copy)  # the grid's database as it stands, its WAL included
    for extra, name in (([], "tiny.png"), (["--y", "sigma"], "tiny-sigma-env_steps.png")):
        result = runner.invoke(app, ["plot", "--group", "tiny", *extra, "--db", str(db)])
        assert result.exit_code == 0, result.output
        assert result.stdout.strip() == str(db.parent / name)
        assert _pixels(db.parent / name).std() > 0.05  # a drawn figure, not a blank one
    plain = runner.invoke(app, ["plot", "1", "--db", str(db)])
    assert plain.exit_code == 0 and (db.parent / "figure.png").exists()
