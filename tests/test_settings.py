"""Where a run's settings come from: the env's shipped file, --config, the CLI; env ids
stored versioned; mistyped options and settings answered with the closest names."""

from __future__ import annotations

import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from mddpg_cli.cli import app
from mddpg_cli.config import PAPER_ENVS
from mddpg_cli.settings import FILES, SETTINGS_DIR, experiment_file
from mddpg_cli.store import Store
from tests.conftest import TINY_CLI

runner = CliRunner()
REPO = Path(__file__).resolve().parents[1]


def train(db: Path, *args: str) -> Any:
    """`mddpg train` with the tiny settings; asserts it succeeded."""
    result = runner.invoke(
        app, ["train", "--db", str(db), *TINY_CLI, "--algo", "ddpg", "--steps", "200", *args]
    )
    assert result.exit_code == 0, result.output
    return result


def stderr_text(result: Any) -> str:
    """stderr with rich's line wrapping undone."""
    return " ".join(result.stderr.split())


def stored_config(db: Path, run_id: int = 1) -> dict[str, Any]:
    return Store(str(db)).get_run(run_id).config


# ------------------------------------------------------------------ the env's file
def test_train_applies_the_envs_settings_file_and_names_it(tmp_path: Path) -> None:
    db = tmp_path / "runs.db"
    result = train(db, "--env", "InvertedPendulum-v5")
    config = stored_config(db)
    assert config["actor_lr"] == 1e-4 and config["eval_every"] == 3000  # the file's values
    assert "settings: inverted_pendulum.toml (the env's)" in stderr_text(result)


def test_no_env_settings_trains_with_the_defaults(tmp_path: Path) -> None:
    db = tmp_path / "runs.db"
    result = train(db, "--env", "InvertedPendulum-v5", "--no-env-settings")
    config = stored_config(db)
    assert config["actor_lr"] == 1e-3 and config["eval_every"] == 5000
    assert "settings: defaults" in stderr_text(result)


def test_config_file_goes_over_the_envs_file_and_cli_options_over_both(tmp_path: Path) -> None:
    exp = tmp_path / "exp.toml"
    exp.write_text('env = "InvertedPendulum-v5"\nactor_lr = 5e-4\ncritic_lr = 5e-4\n')
    db = tmp_path / "runs.db"
    result = train(db, "--config", str(exp), "--critic-lr", "2e-4")
    config = stored_config(db)
    assert config["eval_every"] == 3000  # the env's file: set nowhere else
    assert config["actor_lr"] == 5e-4  # --config over the env's file
    assert config["critic_lr"] == 2e-4  # the CLI over --config
    assert f"inverted_pendulum.toml (the env's), {exp}" in stderr_text(result)


def test_a_config_files_multi_table_applies_when_multi_is_the_default_method(
    tmp_path: Path,
) -> None:
    exp = tmp_path / "exp.toml"
    exp.write_text("[per_algo.multi]\nsigma0 = 0.05\n")
    db = tmp_path / "runs.db"
    result = runner.invoke(
        app, ["train", "--db", str(db), *TINY_CLI, "--steps", "150", "--config", str(exp)]
    )
    assert result.exit_code == 0, result.output
    config = stored_config(db)
    assert (config["algo"], config["sigma0"]) == ("multi", 0.05)


def test_every_paper_env_has_its_settings_file_inside_the_package() -> None:
    for env_id in PAPER_ENVS:
        path = experiment_file(env_id)
        assert path is not None and path.parent == SETTINGS_DIR
        assert path.is_relative_to(REPO / "mddpg_cli")
    assert sorted(p.name for p in SETTINGS_DIR.glob("*.toml")) == sorted(FILES.values())
    for path in (REPO / "experiments").rglob("*.toml"):  # studies, not env settings: one source
        tuned = path.name.endswith("tuned.toml")  # what `study tune` chose for a study
        assert ("methods" in tomllib.loads(path.read_text())) != tuned, path


def test_shipped_settings_files_do_not_point_outside_the_repo() -> None:
    for path in SETTINGS_DIR.glob("*.toml"):
        assert "DESIGN" not in path.read_text(), path


# ------------------------------------------------------------------ --config NAME
def test_config_takes_a_shipped_files_name_from_any_directory(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)  # no experiments/ folder here
    train(Path("runs.db"), "--config", "half_cheetah")
    config = stored_config(tmp_path / "runs.db")
    assert config["env"] == "HalfCheetah-v5" and config["eval_every"] == 10000


def test_an_unknown_config_name_lists_the_shipped_ones_and_writes_nothing(
    tmp_path: Path,
) -> None:
    db = tmp_path / "runs.db"
    result = runner.invoke(app, ["train", "--db", str(db), "--config", "half_cheeta"])
    assert result.exit_code == 1, result.output
    assert "--config half_cheeta" in result.stderr and "half_cheetah," in result.stderr
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.output
    assert not db.exists()


def test_the_wheel_carries_the_settings_files(tmp_path: Path) -> None:
    source = tmp_path / "source"  # a copy, so the build leaves nothing in the repo
    source.mkdir()
    shutil.copy(REPO / "pyproject.toml", source)
    shutil.copy(REPO / "README.md", source)
    shutil.copytree(
        REPO / "mddpg_cli", source / "mddpg_cli", ignore=shutil.ignore_patterns("__pycache__")
    )
    built = subprocess.run(
        [
            *(sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation"),
            *("--wheel-dir", str(tmp_path / "dist"), str(source)),
        ],
        capture_output=True,
        text=True,
    )
    assert built.returncode == 0, built.stderr
    (wheel,) = (tmp_path / "dist").glob("mddpg-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    for name in FILES.values():
        assert f"mddpg_cli/settings/{name}" in names


# ------------------------------------------------------------------ versioned env ids
def test_an_env_id_without_a_version_is_stored_versioned(tmp_path: Path) -> None:
    db = tmp_path / "runs.db"
    train(db, "--env", "Pendulum")
    assert Store(str(db)).get_run(1).env_id == "Pendulum-v1"
    assert stored_config(db)["env"] == "Pendulum-v1"
    listed = runner.invoke(app, ["runs", "--db", str(db), "--env", "Pendulum-v1"])
    assert listed.exit_code == 0, listed.output
    assert "1 run(s)" in listed.stdout


def test_an_env_id_without_a_version_gets_its_envs_settings(tmp_path: Path) -> None:
    db = tmp_path / "runs.db"
    result = train(db, "--env", "InvertedPendulum")
    assert stored_config(db)["actor_lr"] == 1e-4
    assert "on InvertedPendulum-v5, settings: inverted_pendulum.toml" in stderr_text(result)


# ------------------------------------------------------------------ close names
def test_an_unknown_option_suggests_the_closest_real_options(tmp_path: Path) -> None:
    result = runner.invoke(app, ["train", "--db", str(tmp_path / "runs.db"), "--lr", "1e-4"])
    assert result.exit_code == 1, result.output
    assert "no such option: --lr; did you mean --actor-lr, --critic-lr?" in result.stderr
    assert "--algo" not in result.stderr and result.stderr.count("\n") == 1


def test_a_misspelt_option_suggests_its_spelling(tmp_path: Path) -> None:
    result = runner.invoke(app, ["train", "--hiden", "64"])
    assert result.exit_code == 1, result.output
    assert "did you mean --hidden?" in result.stderr


def test_set_with_an_unknown_key_names_it_and_the_close_settings(tmp_path: Path) -> None:
    db = tmp_path / "runs.db"
    result = runner.invoke(app, ["compare", "--db", str(db), "--set", "lr=1e-4"])
    assert result.exit_code == 1, result.output
    assert "--set 'lr=1e-4': unknown setting 'lr'; did you mean actor_lr, critic_lr?" in (
        result.stderr
    )
    assert result.stderr.count("\n") == 1
    assert not db.exists()  # refused before the database is made


def test_an_unknown_setting_in_a_config_file_names_the_close_ones(tmp_path: Path) -> None:
    exp = tmp_path / "exp.toml"
    exp.write_text("hiden = 64\n")
    result = runner.invoke(app, ["train", "--db", str(tmp_path / "runs.db"), "--config", str(exp)])
    assert result.exit_code == 1, result.output
    assert "unknown setting 'hiden'; did you mean hidden?" in result.stderr
    assert "critic_lr" not in result.stderr  # the close ones, not all 36 names


def test_resume_refuses_the_env_settings_switch(tmp_path: Path) -> None:
    db = tmp_path / "runs.db"
    train(db)
    result = runner.invoke(app, ["train", "--db", str(db), "--resume", "1", "--no-env-settings"])
    assert result.exit_code == 1, result.output
    assert "drop --config/--name/--env-settings" in result.stderr


def test_env_settings_and_no_env_settings_together_are_refused(tmp_path: Path) -> None:
    db = tmp_path / "runs.db"
    args = ["train", "--db", str(db), "--env-settings", "--no-env-settings"]
    result = runner.invoke(app, args)
    assert result.exit_code == 1, result.output
    assert "give --env-settings or --no-env-settings, not both" in result.stderr
    assert not db.exists()


def test_train_takes_set_key_value_as_compare_does_with_a_python_bool_too(tmp_path: Path) -> None:
    db = tmp_path / "runs.db"
    result = runner.invoke(
        app,
        ["train", "--db", str(db), *TINY_CLI, "--steps", "150", "--set", "critic_layer_norm=True"],
    )
    assert result.exit_code == 0, result.output
    assert stored_config(db)["critic_layer_norm"] is True


@pytest.mark.parametrize(
    ("sets", "message"),
    [
        (["--set", "no_such=1"], "unknown setting 'no_such'"),
        (["--set", "hidden=16", "--hidden", "32"], "give --hidden or --set hidden=..., not both"),
        (["--set", "multi.agents=5"], "one run has one method"),
    ],
)
def test_train_refuses_a_bad_set_in_one_line(tmp_path: Path, sets: list[str], message: str) -> None:
    db = tmp_path / "runs.db"
    result = runner.invoke(app, ["train", "--db", str(db), *sets])
    assert result.exit_code == 1 and message in result.stderr, result.output
    assert result.stderr.count("\n") == 1 and not db.exists()
