"""Run or resume the study of `paper.toml` through `mddpg compare` (`make paper`).

Each env's group is one compare grid (the three methods x the study seeds) in its own
database beside this file (`experiments/paper/<env>.db`, group `paper-<env>`): a group
that exists is resumed (finished runs kept, interrupted ones continued), one that does
not is started. `--envs` picks some envs; `--dry-run` prints the commands only.
"""

from __future__ import annotations

import argparse
import shlex
import sqlite3
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent


def short(env_id: str) -> str:
    """`HalfCheetah-v5` -> `half_cheetah`: the database's and the group's name."""
    name = env_id.split("-v")[0]
    return "".join("_" + c.lower() if c.isupper() else c for c in name).lstrip("_")


def has_group(db: Path, group: str) -> bool:
    if not db.exists():
        return False
    with sqlite3.connect(db) as con:
        return (
            con.execute("select 1 from runs where group_name = ?", (group,)).fetchone() is not None
        )


def compare_command(
    env_id: str,
    algos: list[str],
    *,
    seeds: int,
    steps: int,
    group: str,
    db: Path,
    out: Path,
    settings: dict[str, Any],
    first_seed: int = 0,
) -> list[str]:
    """`mddpg compare` for one group, with `--resume` once the group has runs in `db`."""
    args = [
        sys.executable, "-m", "mddpg_cli.cli", "compare",
        "--envs", env_id, "--algos", ",".join(algos),
        "--seeds", str(seeds), "--first-seed", str(first_seed), "--steps", str(steps),
        "--group", group, "--db", str(db), "--out", str(out),
    ]  # fmt: skip
    args += [a for key, value in settings.items() for a in ("--set", f"{key}={value}")]
    if has_group(db, group):
        args.append("--resume")
    return args


def study_settings(study: dict[str, Any], env_id: str) -> dict[str, Any]:
    """The `--set` pairs of an env's runs: the study's, the env's table's, then the tuned
    settings (experiments/paper/tune.py), shared ones, then each method's own."""
    table = study["env"][env_id]
    settings = {**study.get("settings", {}), **{k: v for k, v in table.items() if k != "steps"}}
    tuned_file = HERE / "tuned.toml"
    tuned = tomllib.loads(tuned_file.read_text()).get(env_id, {}) if tuned_file.exists() else {}
    for part, values in tuned.items():
        prefix = "" if part == "shared" else f"{part}."
        settings.update({f"{prefix}{k}": v for k, v in values.items()})
    return settings


def command(study: dict[str, Any], env_id: str) -> list[str]:
    return compare_command(
        env_id,
        study["algos"],
        seeds=study["seeds"],
        steps=study["env"][env_id]["steps"],
        group=f"paper-{short(env_id)}",
        db=HERE / f"{short(env_id)}.db",
        out=HERE / f"{short(env_id)}.png",
        settings=study_settings(study, env_id),
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--study", default=str(HERE / "paper.toml"))
    parser.add_argument("--envs", help="comma-separated env ids (default: every env of the study)")
    parser.add_argument("--dry-run", action="store_true")
    args = parser.parse_args()
    study = tomllib.loads(Path(args.study).read_text())
    envs = args.envs.split(",") if args.envs else list(study["env"])
    for env_id in envs:
        if env_id not in study["env"]:
            print(f"error: {env_id} is not an env of {args.study}", file=sys.stderr)
            return 1
        cmd = command(study, env_id)
        print(shlex.join(cmd), flush=True)
        if not args.dry_run:
            subprocess.run(cmd, check=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
