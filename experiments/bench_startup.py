"""How soon a small grid trains: seconds from the command to its runs' first steps.

`mddpg compare --envs Pendulum-v1 --algos ddpg --seeds 3 --jobs 1` (64-64 networks, one
pack of three runs), eager and with the compiled update, each run once to warm the
caches (the compile cache and the kept rates) and then timed: the seconds from starting
the command to the moment the pack's runs are created in the database, which is when
they take their first step (the pack is built and compiled by then), and to the
command's end. Writes experiments/bench_startup.json with the CPU.

    .venv/bin/python experiments/bench_startup.py
"""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

from machine import cpu

MDDPG = str(Path(sys.executable).with_name("mddpg"))
GRID = ["compare", "--envs", "Pendulum-v1", "--algos", "ddpg", "--seeds", "3", "--jobs", "1"]
GRID += ["--steps", "2000", "--set", "hidden=64", "--group", "startup"]


def launch(db: Path, extra: list[str]) -> dict[str, float]:
    """One grid into `db`: seconds to its runs' first steps and to its end."""
    started = time.time()
    subprocess.run(
        [MDDPG, *GRID, *extra, "--db", str(db)], check=True, capture_output=True, text=True
    )
    ended = time.time()
    with sqlite3.connect(db) as con:
        first = con.execute("select min(started_at) from runs").fetchone()[0]
    at = datetime.fromisoformat(first).replace(tzinfo=UTC).timestamp()
    return {"first_step_s": at - started, "total_s": ended - started}


def main() -> None:
    out: dict[str, object] = {"cpu": cpu(), "command": " ".join(["mddpg", *GRID])}
    print(out["cpu"])
    with tempfile.TemporaryDirectory() as folder:
        for name, extra in (("eager", []), ("compiled", ["--set", "compile=on"])):
            launch(Path(folder) / f"warm-{name}.db", extra)  # fills the caches
            timed = launch(Path(folder) / f"{name}.db", extra)
            out[name] = timed
            print(
                f"{name}: first step {timed['first_step_s']:.1f} s after the command, "
                f"done after {timed['total_s']:.1f} s"
            )
    path = Path(__file__).with_name("bench_startup.json")
    path.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
