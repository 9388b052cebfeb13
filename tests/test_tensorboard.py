"""TensorBoard event files: `export --tensorboard` and `--tensorboard` on train, compare
and study run, read back with TensorBoard's own reader and checked against the
database row by row (values as the float32 an event holds)."""

from __future__ import annotations

import contextlib
import sqlite3
import subprocess
import sys
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from typer.testing import CliRunner, Result

from mddpg_cli.cli import app
from mddpg_cli.tensorboard import MISSING, safe

runner = CliRunner()
TINY = [
    "--hidden",
    "16",
    "--batch-size",
    "32",
    "--learning-starts",
    "64",
    "--eval-episodes",
    "1",
    "--threads",
    "1",
]
PENDULUM = ["--env", "Pendulum-v1", *TINY, "--eval-every", "200"]
# The episodes' columns of each training tag (parameter noise: sigma and distance too).
TRAIN_TAGS = {"train/return": "episode_return", "train/critic_loss": "critic_loss"}
TRAIN_TAGS["train/actor_loss"] = "actor_loss"
PARAM_TAGS = {"train/sigma": "sigma", "train/distance": "distance"}

Points = list[tuple[int, float, float]]  # (step, value, wall time) of one tag


def _grouped_folders(out: Path) -> list[str]:
    """The run folders under `out` of runs in a group: GROUP/ENV/METHOD/seedSEED-runID."""
    return sorted(str(p.relative_to(out)) for p in out.glob("*/*/*/*"))


def _check_folders(db: Path, out: Path, folders: list[str]) -> None:
    """Each run folder's curves are its run's in the database (the run id ends the name)."""
    for folder in folders:
        _check_against_db(db, int(folder.rsplit("run", 1)[1]), out / folder)


def _invoke(*args: str) -> Result:
    result = runner.invoke(app, list(args))
    assert result.exit_code == 0, result.output
    return result


def _train(db: Path, *args: str) -> int:
    """`mddpg train` into `db`; returns the run id it prints."""
    result = _invoke("train", "--db", str(db), *PENDULUM, *args)
    return int(next(line for line in result.stdout.splitlines() if line.startswith("run "))[4:])


def _query(db: Path, sql: str, *args: object) -> list[tuple[Any, ...]]:
    with contextlib.closing(sqlite3.connect(db)) as con:
        return con.execute(sql, args).fetchall()


def _events(folder: Path) -> dict[str, Points]:
    """Every scalar tag of one run folder as TensorBoard reads it (nothing sampled away)."""
    assert folder.is_dir(), folder
    reader = EventAccumulator(str(folder), size_guidance={"scalars": 0})
    reader.Reload()
    return {
        tag: [(e.step, e.value, e.wall_time) for e in reader.Scalars(tag)]
        for tag in reader.Tags()["scalars"]
    }


def _both(folder: Path) -> dict[str, Points]:
    """A run's tags on both clocks: its folder's (env steps) and agent_steps/ (agent steps)."""
    return {**_events(folder), **_events(folder / "agent_steps")}


def _start(db: Path, run_id: int) -> float:
    ((started,),) = _query(db, "select started_at from runs where id = ?", run_id)
    return datetime.fromisoformat(started).replace(tzinfo=UTC).timestamp()


def _f32(value: float) -> float:
    return float(np.float32(value))


def _expected(db: Path, run_id: int, sql: str) -> tuple[Points, Points]:
    """Rows (env_steps, agent_steps, wall_s, value) of `sql` as the points of a tag over
    env steps and over agent steps, None values left out as the writers leave them."""
    start = _start(db, run_id)
    rows = [r for r in _query(db, sql, run_id) if r[3] is not None]
    return (
        [(e, _f32(v), start + w) for e, _, w, v in rows],
        [(a, _f32(v), start + w) for _, a, w, v in rows],
    )


def _check_against_db(db: Path, run_id: int, folder: Path) -> dict[str, Points]:
    """The run folder's eval and training curves equal the database's rows exactly."""
    found = _both(folder)
    clocks = (
        "select env_steps, env_steps / (select agents from runs where id = run_id), wall_s, "
        "{} from {} where run_id = ? order by idx"
    )  # the agent-step clock: env steps / agents, whole steps
    by_tag = {
        "eval/return": clocks.format("mean_return", "evaluations"),
        **{t: clocks.format(c, "episodes") for t, c in (TRAIN_TAGS | PARAM_TAGS).items()},
    }
    for tag, sql in by_tag.items():
        by_env, by_agent = _expected(db, run_id, sql)
        assert found.get(tag, []) == by_env, tag
        assert found.get(f"agent_steps/{tag}", []) == by_agent, tag
    assert found["eval/return"], "no evaluations written"
    return found


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A ddpg-param run (seed 3) and a multi run of 3 agents, each also written live
    under `live/` (the database and that folder)."""
    folder = tmp_path_factory.mktemp("tb")
    db, live = folder / "runs.db", folder / "live"
    param = ["--algo", "ddpg-param", "--seed", "3", "--steps", "800"]
    assert _train(db, *param, "--tensorboard", str(live)) == 1
    multi = ["--algo", "multi", "--agents", "3", "--steps", "1200"]
    assert _train(db, *multi, "--tensorboard", str(live)) == 2
    return db, live


def test_export_writes_each_run_s_stored_curves_in_a_folder_of_its_own(
    trained: tuple[Path, Path], tmp_path: Path
) -> None:
    db, _ = trained
    out = tmp_path / "tb"
    result = _invoke("export", "1", "2", "--tensorboard", str(out), "--db", str(db))
    assert result.stdout.startswith(f"{out} (2 run folder(s), ")
    runs = sorted(str(p.parent.relative_to(out)) for p in out.rglob("events.out.tfevents.*"))
    assert runs == [
        "Pendulum-v1/ddpg-param/seed3-run1",
        "Pendulum-v1/ddpg-param/seed3-run1/agent_steps",
        "Pendulum-v1/multi/seed0-run2",
        "Pendulum-v1/multi/seed0-run2/agent_steps",
    ]
    param = _check_against_db(db, 1, out / "Pendulum-v1/ddpg-param/seed3-run1")
    assert set(param) == {
        f"{clock}{tag}"
        for clock in ("", "agent_steps/")
        for tag in {"eval/return", *TRAIN_TAGS, *PARAM_TAGS}
    }
    assert [step for step, _, _ in param["eval/return"]] == [200, 400, 600, 800]
    assert len(param["train/sigma"]) == 4  # one per episode


def test_a_multi_run_has_every_agent_s_training_return(
    trained: tuple[Path, Path], tmp_path: Path
) -> None:
    db, _ = trained
    _invoke("export", "2", "--tensorboard", str(tmp_path), "--db", str(db))
    folder = tmp_path / "Pendulum-v1/multi/seed0-run2"
    found = _check_against_db(db, 2, folder)
    start = _start(db, 2)
    sql = (
        "select e.env_steps, e.env_steps / 3, e.wall_s, a.episode_return from agent_episodes a "
        "join episodes e on e.run_id = a.run_id and e.idx = a.episode "
        "where a.run_id = ? and a.agent = ? order by e.idx"
    )
    for agent in range(3):
        rows = _query(db, sql, 2, agent)
        assert found[f"agents/{agent}/return"] == [(e, _f32(r), start + w) for e, _, w, r in rows]
        by_agent = [(a, _f32(r), start + w) for _, a, w, r in rows]
        assert found[f"agent_steps/agents/{agent}/return"] == by_agent
    assert "agents/3/return" not in found and len(rows) == 2  # 3 agents, 2 episodes
    assert found["agent_steps/eval/return"][-1][0] == 400  # 1,200 env steps of 3 agents


def test_exporting_again_replaces_the_run_s_events_and_keeps_other_files(
    trained: tuple[Path, Path], tmp_path: Path
) -> None:
    db, _ = trained
    _invoke("export", "1", "--tensorboard", str(tmp_path), "--db", str(db))
    folder = tmp_path / "Pendulum-v1/ddpg-param/seed3-run1"
    first = _both(folder)
    (folder / "notes.txt").write_text("mine")
    _invoke("export", "--env", "Pendulum-v1", "--tensorboard", str(tmp_path), "--db", str(db))
    assert _both(folder) == first  # not one point twice
    assert len(list(folder.glob("events.out.tfevents.*"))) == 1
    assert (folder / "notes.txt").read_text() == "mine"


def test_train_writes_as_it_trains_what_export_writes(
    trained: tuple[Path, Path], tmp_path: Path
) -> None:
    db, live = trained
    _invoke("export", "1", "2", "--tensorboard", str(tmp_path), "--db", str(db))
    for run in ("ddpg-param/seed3-run1", "multi/seed0-run2"):
        written = _both(live / "Pendulum-v1" / run)
        assert written == _both(tmp_path / "Pendulum-v1" / run), run
        assert written["eval/return"] and written["train/return"]


@pytest.mark.parametrize(
    "args",
    [
        ["export", "1", "--tensorboard", "DIR", "--out", "x.csv"],
        ["export", "1", "--tensorboard", "DIR", "--table", "runs", "--out", "-"],
        ["compare", "--report", "--group", "g", "--tensorboard", "DIR"],
    ],
)
def test_tensorboard_with_a_table_or_a_report_is_refused_in_one_line(
    trained: tuple[Path, Path], tmp_path: Path, args: list[str]
) -> None:
    db, _ = trained
    args = [str(tmp_path / "tb") if a == "DIR" else a for a in args]
    result = runner.invoke(app, [*args, "--db", str(db)])
    assert result.exit_code == 1 and result.stderr.count("\n") == 1, result.output
    if args[0] == "export":
        dropped = "--table and --out" if "--table" in args else "--out"
        said = f"error: --tensorboard writes event files, not a table; drop {dropped}.\n"
        assert result.stderr == said
    else:
        assert "`mddpg export --tensorboard DIR --group g`" in result.stderr
    assert not (tmp_path / "tb").exists()


def test_a_directory_that_cannot_be_written_is_refused_in_one_line(
    trained: tuple[Path, Path], tmp_path: Path
) -> None:
    db, _ = trained
    (tmp_path / "notes").write_text("not a directory")
    for args in (["export", "1"], ["train", *PENDULUM, "--steps", "200"]):
        target = tmp_path / "notes" / "tb"
        result = runner.invoke(app, [*args, "--tensorboard", str(target), "--db", str(db)])
        assert result.exit_code == 1, result.output
        assert result.stderr == (
            f"error: --tensorboard {target}: {tmp_path / 'notes'} is a file; give a "
            "directory that can be written.\n"
        )
    assert _query(db, "select count(*) from runs") == [(2,)]  # no run started


def test_without_the_tensorboard_package_the_option_is_refused_in_one_line(
    trained: tuple[Path, Path], tmp_path: Path
) -> None:
    db, _ = trained
    hidden = "import sys; sys.modules['tensorboard'] = None; from mddpg_cli.cli import main; main()"
    out, fresh = tmp_path / "tb", tmp_path / "fresh.db"
    for args in (
        ["export", "1", "--db", str(db)],
        ["train", *PENDULUM, "--steps", "200", "--db", str(fresh)],
        ["compare", "--envs", "Pendulum-v1", "--seeds", "1", "--db", str(fresh)],
    ):
        result = subprocess.run(
            [sys.executable, "-c", hidden, *args, "--tensorboard", str(out)],
            capture_output=True,
            text=True,
        )
        assert (result.returncode, result.stderr) == (1, f"error: {MISSING}\n"), args
    assert not out.exists() and not fresh.exists()  # refused before anything is made


def test_a_run_trained_on_continues_its_curve(tmp_path: Path) -> None:
    db, out = tmp_path / "runs.db", tmp_path / "tb"
    _train(db, "--algo", "ddpg", "--steps", "400", "--keep-checkpoint", "--tensorboard", str(out))
    _invoke("train", "--resume", "1", "--steps", "800", "--tensorboard", str(out), "--db", str(db))
    folder = out / "Pendulum-v1/ddpg/seed0-run1"
    found = _check_against_db(db, 1, folder)
    assert [step for step, _, _ in found["eval/return"]] == [200, 400, 600, 800]
    for tag, points in found.items():
        steps = [step for step, _, _ in points]
        assert steps == sorted(set(steps)), tag  # strictly increasing: nothing twice
    assert len(list(folder.glob("events.out.tfevents.*"))) == 2  # one per session
    exported = tmp_path / "exported"
    _invoke("export", "1", "--tensorboard", str(exported), "--db", str(db))
    assert _both(exported / "Pendulum-v1/ddpg/seed0-run1") == found


def test_a_run_resumed_after_a_hard_stop_drops_what_it_writes_again(tmp_path: Path) -> None:
    from mddpg_cli import runner as training
    from mddpg_cli.config import build_config

    db, out = tmp_path / "runs.db", tmp_path / "tb"
    settings = {
        "algo": "multi", "agents": 2, "env": "Pendulum-v1", "steps": 2400, "hidden": 16,
        "batch_size": 32, "learning_starts": 64, "eval_episodes": 1, "threads": 1,
        "eval_every": 400, "checkpoint_every": 800,
    }  # fmt: skip

    def hard_stop(p: Any) -> None:  # a second Ctrl-C: stop now, past the checkpoint at 800
        if p.env_steps >= 1400:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        training.execute(build_config(settings), str(db), progress=hard_stop, tensorboard=out)
    folder = out / "Pendulum-v1/multi/seed0-run1"
    before = _both(folder)
    assert _query(db, "select status, checkpoint_env_steps from runs") == [("interrupted", 800)]
    # written past the checkpoint (1,200 env steps, 600 agent steps): the resume writes
    # them again, on both clocks
    assert [s for s, _, _ in before["eval/return"]] == [400, 800, 1200]
    assert [s for s, _, _ in before["agent_steps/eval/return"]] == [200, 400, 600]
    _invoke("train", "--resume", "1", "--tensorboard", str(out), "--db", str(db))
    found = _check_against_db(db, 1, folder)
    assert [s for s, _, _ in found["eval/return"]] == [400, 800, 1200, 1600, 2000, 2400]
    for tag, points in found.items():
        steps = [step for step, _, _ in points]
        assert steps == sorted(set(steps)), tag
    assert found["eval/return"][:2] == before["eval/return"][:2]  # kept up to the checkpoint


def test_compare_writes_one_folder_per_run_under_its_group(tmp_path: Path) -> None:
    db, out = tmp_path / "runs.db", tmp_path / "tb"
    sets = [f"--set={k}={v}" for k, v in (("hidden", 16), ("batch_size", 32))]
    sets += [f"--set={k}={v}" for k, v in (("learning_starts", 64), ("eval_every", 200))]
    _invoke(
        "compare", "--envs", "Pendulum-v1", "--algos", "ddpg,multi", "--seeds", "1",
        "--steps", "400", "--jobs", "2", "--group", "tb grid", *sets, "--set=eval_episodes=1",
        "--tensorboard", str(out), "--db", str(db), "--out", str(tmp_path / "grid.png"),
    )  # fmt: skip
    runs = dict(_query(db, "select algo, id from runs"))
    assert set(runs) == {"ddpg", "multi"}
    folders = _grouped_folders(out)
    assert folders == [
        f"tb_grid/Pendulum-v1/ddpg/seed0-run{runs['ddpg']}",
        f"tb_grid/Pendulum-v1/multi/seed0-run{runs['multi']}",
    ]
    _check_folders(db, out, folders)


STUDY = """
name = "tb"
seeds = 1
db = "{env}.db"
group = "tb-{env}"

[settings]
hidden = 16
batch_size = 32
learning_starts = 64
eval_episodes = 1

[env."Pendulum-v1"]
steps = 400
eval_every = 200

[methods]
ddpg = { algo = "ddpg" }
multi-n2 = { algo = "multi", agents = 2 }
"""


def test_study_run_writes_one_folder_per_run_named_by_its_method(tmp_path: Path) -> None:
    (tmp_path / "study.toml").write_text(STUDY)
    out = tmp_path / "tb"
    _invoke("study", "run", str(tmp_path / "study.toml"), "--tensorboard", str(out))
    (db,) = tmp_path.glob("*.db")
    ((group,),) = _query(db, "select distinct group_name from runs")
    runs = dict(_query(db, "select algo, id from runs"))
    folders = _grouped_folders(out)
    assert folders == [
        f"{group}/Pendulum-v1/ddpg/seed0-run{runs['ddpg']}",
        f"{group}/Pendulum-v1/multi-n2/seed0-run{runs['multi']}",
    ]
    _check_folders(db, out, folders)


@pytest.mark.parametrize(
    ("name", "folder"),
    [("ALE/Pong-v5", "ALE_Pong-v5"), ("paper run 2", "paper_run_2"), ("..", "_"), ("", "_")],
)
def test_a_name_becomes_one_safe_folder_name(name: str, folder: str) -> None:
    assert safe(name) == folder
