"""The grid estimate against the paper study's measured groups, sitting by sitting.

Each env's group of the paper study ran in two sittings (seeds 0-4, then seeds 5-9), each
two packs on 2 cores. For each sitting this prints its measured wall time (its longest
pack's clock), and the estimate `compare` and `study run` would have printed for its
packs: with rates measured here, and with those rates scaled to the study's tuning
database (the runs a user has before the study starts). The results go to
experiments/check_estimate.json with the CPU and the load average.

    .venv/bin/python experiments/check_estimate.py
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from machine import cpu

from mddpg_cli import cost
from mddpg_cli.config import stored_config
from mddpg_cli.store import Store

PAPER = Path(__file__).parent / "paper"
GROUPS = ("pendulum", "inverted_pendulum", "inverted_double_pendulum", "half_cheetah")


def main() -> None:
    tuning = Store(str(PAPER / "tuning.db"), create=False)
    load = os.getloadavg()[0]
    rows = []
    for name in GROUPS:
        store = Store(str(PAPER / f"{name}.db"), create=False)
        packs: dict[str, list] = {}
        for run in store.runs():
            packs.setdefault(run.pack or f"run-{run.id}", []).append(run)
        sittings: dict[int, list[list]] = {}
        for runs in packs.values():
            sittings.setdefault(min(r.seed for r in runs), []).append(runs)
        for first, sitting in sorted(sittings.items()):
            configs = [[stored_config(dict(r.config)) for r in runs] for runs in sitting]
            wall = max(r.wall_s for runs in sitting for r in runs)
            measured = cost.estimate(configs, workers=2).seconds
            scaled = cost.estimate(configs, workers=2, stores=[tuning])
            seeds = f"{first}-{max(r.seed for runs in sitting for r in runs)}"
            row = {
                "group": name,
                "seeds": seeds,
                "packs": len(sitting),
                "measured_s": round(wall),
                "estimate_measured_s": round(measured),
                "ratio_measured": round(measured / wall, 2),
                "estimate_scaled_s": round(scaled.seconds),
                "ratio_scaled": round(scaled.seconds / wall, 2),
                "source": next(iter(scaled.sources.values())),
            }
            rows.append(row)
            print(
                f"{name:26s} seeds {seeds}: measured {wall:6.0f} s, estimate "
                f"{measured:6.0f} s ({measured / wall:.2f}) measured here, "
                f"{scaled.seconds:6.0f} s ({scaled.seconds / wall:.2f}) scaled to the tuning db",
                flush=True,
            )
    out = {"cpu": cpu(), "cores": os.cpu_count(), "load_before": round(load, 2), "rows": rows}
    path = Path(__file__).with_suffix(".json")
    path.write_text(json.dumps(out, indent=1) + "\n")
    print(f"CPU {out['cpu']}, load {load:.1f} before; wrote {path}")


if __name__ == "__main__":
    main()
