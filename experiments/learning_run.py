"""One training run of a learning check (`check_learning.py`, `check_bf16.py`).

Each run takes its env's experiment file (the settings `compare` uses too), the given
overrides and one torch thread, and goes through the code path of `mddpg train`.
"""

from __future__ import annotations

import time
from typing import Any


def train_to_final(
    env: str, algo: str, seed: int, db: str, **overrides: Any
) -> tuple[int, float, float]:
    """Train one run into `db`; returns its run id, final eval return and wall seconds."""
    from mddpg_cli.runner import execute, resolve
    from mddpg_cli.settings import resolve_settings
    from mddpg_cli.store import Store

    started = time.perf_counter()
    cli = {"algo": algo, "env": env, "seed": seed, **overrides}
    config = resolve(resolve_settings(cli, {"threads": 1}).values)
    run_id, _ = execute(config, db)
    run = Store(db).get_run(run_id)
    assert run.final_return is not None
    return run_id, run.final_return, time.perf_counter() - started
