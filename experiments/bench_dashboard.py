"""The dashboard's two costs, measured: how fast its pages load, and what an open page
costs the training it watches.

1. Page loads: `mddpg dashboard --study experiments/paper/paper.toml` (the paper study's
   four databases, 120 study runs): the seconds from the command's start until every
   page's data has been answered once (it computes the pages at start), then each page opened in
   headless Chromium, REPEATS times: milliseconds from the navigation's start to the
   page's charts and tables drawn (the page's `drawnAt`), median and max.
2. The training it watches: one pack of 15 ddpg runs on Pendulum-v1 (`mddpg compare
   --seeds 15 --pack 15 --jobs 1`), trained ROUNDS times with nothing watching and ROUNDS
   times with the dashboard serving it and Chromium polling its group page (every 2 s),
   in turn (closed, open, closed, ...); each round's env steps/s is the pack's env steps
   over its training wall time (the runs' wall_s). The ratio open/closed is the figure
   (target: at least 0.97).

Writes experiments/bench_dashboard.json with the CPU.

    .venv/bin/python experiments/bench_dashboard.py [--rounds 2] [--steps 6000]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sqlite3
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from machine import cpu

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from tests.browser import chromium, dashboard  # noqa: E402

MDDPG = str(Path(sys.executable).with_name("mddpg"))
STUDY = ROOT / "experiments" / "paper" / "paper.toml"
PAGES = {
    "runs (every run of the four databases)": "/",
    "study, env steps": "/study/0?x=env_steps",
    "study, agent steps": "/study/0?x=agent_steps",
    "group paper-half_cheetah": "/db/3/group?name=paper-half_cheetah",
    "run (HalfCheetah, multi)": "/db/3/run/9",
    "tuning (40 trials)": "/study/0/tuning",
}


def page_loads(repeats: int) -> dict[str, object]:
    started = time.monotonic()
    with dashboard("--study", str(STUDY), refresh=2.0) as url, chromium() as browser:
        import urllib.request

        for path in PAGES.values():  # each page's data once: all computed at the start
            api = "/api" + (path if path != "/" else "/runs")
            with urllib.request.urlopen(url + api, timeout=600) as r:
                r.read()
        first = time.monotonic() - started
        loads: dict[str, dict[str, float]] = {}
        for name, path in PAGES.items():
            times = []
            for _ in range(repeats):
                browser.get(url + path)
                wait_for(browser, "return window.drawnAt !== undefined")
                times.append(float(browser.execute_script("return window.drawnAt")))
            loads[name] = {"median_ms": statistics.median(times), "max_ms": max(times)}
            print(f"{name}: median {loads[name]['median_ms']:.0f} ms, max {max(times):.0f} ms")
    print(f"every page's data answered {first:.1f} s after the start")
    return {"first_answer_s": first, "pages": loads}


def wait_for(browser: object, script: str) -> None:
    from selenium.webdriver.support.ui import WebDriverWait

    WebDriverWait(browser, 600).until(lambda b: b.execute_script(script))


def train_round(db: Path, group: str, steps: int) -> float:
    """One pack of 15 runs into `db`; its env steps per second of training."""
    command = [
        MDDPG, "compare", "--envs", "Pendulum-v1", "--algos", "ddpg", "--seeds", "15",
        "--pack", "15", "--jobs", "1", "--steps", str(steps), "--group", group,
        "--db", str(db), "--out", str(db.with_suffix(f".{group}.png")),
    ]  # fmt: skip
    subprocess.run(command, check=True, capture_output=True, text=True)
    with contextlib.closing(sqlite3.connect(db)) as con:
        total, wall = con.execute(
            "SELECT sum(env_steps), max(wall_s) FROM runs WHERE group_name = ?", (group,)
        ).fetchone()
    return float(total) / float(wall)


def watched_round(db: Path, group: str, steps: int) -> float:
    """As train_round, with the dashboard open on the group's page while it trains."""
    import threading

    result: dict[str, float] = {}
    trainer = threading.Thread(target=lambda: result.update(rate=train_round(db, group, steps)))
    trainer.start()
    while not has_group(db, group):  # the page opens once the group exists
        time.sleep(0.2)
    with dashboard("--db", str(db), refresh=2.0) as url, chromium() as browser:
        browser.get(f"{url}/db/0/group?name={group}")
        trainer.join()
    return result["rate"]


def has_group(db: Path, group: str) -> bool:
    if not db.exists():
        return False
    with (
        contextlib.suppress(sqlite3.OperationalError),
        contextlib.closing(sqlite3.connect(db)) as con,
    ):
        return (
            con.execute("SELECT 1 FROM runs WHERE group_name = ?", (group,)).fetchone() is not None
        )
    return False


def training(rounds: int, steps: int) -> dict[str, object]:
    folder = Path(tempfile.mkdtemp(prefix="bench-dashboard-"))
    db = folder / "runs.db"
    train_round(db, "warm-up", 1000)  # the compile cache and the kept rates, once
    closed, watched = [], []
    for k in range(rounds):
        closed.append(train_round(db, f"closed{k}", steps))
        watched.append(watched_round(db, f"open{k}", steps))
        print(f"round {k}: closed {closed[-1]:,.0f}, open {watched[-1]:,.0f} env steps/s")
    ratio = statistics.mean(watched) / statistics.mean(closed)
    print(f"open / closed: {ratio:.3f} (target: at least 0.97)")
    return {"closed": closed, "open": watched, "ratio": ratio, "steps_per_run": steps}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--steps", type=int, default=6000)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    result = {"cpu": cpu(), "page_loads": page_loads(args.repeats)}
    result["training"] = training(args.rounds, args.steps)
    out = Path(__file__).with_name("bench_dashboard.json")
    out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
