"""`mddpg study plan`: what the last report's undecided comparisons ask for, read back
from its report.json (the verdict fields `verdicts.fields` writes)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mddpg_cli.errors import MddpgError
from mddpg_cli.study_file import Study

# A sparse record's comparisons: its success rate, then its first reward per clock.
SPARSE_PARTS = ("success", "env_steps", "agent_steps")


@dataclass(frozen=True)
class Ask:
    question: str
    method: str
    seeds: int | None  # per method for 80% power; None: no seed count up to 500 does
    power: float | None  # at the study's seeds
    have: int
    cannot: bool  # the study's seeds cannot reach the level at all

    def text(self) -> str:
        now = f"power {self.power:.2f} at {self.have} seeds" if self.power is not None else ""
        if self.cannot:
            now = f"{self.have} seeds cannot reach the level whatever the scores"
        need = f"about {self.seeds} seeds per method" if self.seeds else "more than 500 seeds"
        return f"{self.question} against {self.method}: {now}; {need} for 80%"


def read_records(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        raise MddpgError(
            f"no report at {path}; run `mddpg study report` first, or give --report FILE."
        )
    try:
        records = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise MddpgError(f"{path} is not a report.json ({exc}); give --report FILE.") from None
    if not isinstance(records, list):
        raise MddpgError(f"{path} is not a report.json (no list of records).")
    return records


def asks(records: list[dict[str, Any]]) -> dict[str, list[Ask]]:
    """env -> the undecided comparisons of its records, in report order."""
    found: dict[str, list[Ask]] = {}
    for r in records:
        env = r.get("env_id")
        if env is None or env == "aggregate":
            continue
        parts = [""] if r.get("table") is None else [f"{p}_" for p in SPARSE_PARTS]
        for part in parts:
            if r.get(f"{part}verdict") != "no clear difference":
                continue
            what = _question(r, part)
            found.setdefault(env, []).append(
                Ask(
                    what, r["method"], r.get(f"{part}seeds_for_power"), r.get(f"{part}power"),
                    int(r.get("seeds", 0)), bool(r.get(f"{part}seeds_cannot_decide")),
                )
            )  # fmt: skip
    return found


def _question(record: dict[str, Any], part: str) -> str:
    if not part:
        clock = "env steps" if record.get("x") == "env_steps" else "agent steps"
        return f"score at equal {clock}"
    if part == "success_":
        return "success rate"
    clock = "env steps" if part == "env_steps_" else "agent steps"
    return f"first reward at equal {clock}"


def more_seeds(study: Study, env: str, count: int) -> tuple[int, ...]:
    """The env's study seeds grown to `count`: its own first, then the lowest seeds that
    are not tuning seeds."""
    seeds = list(study.seeds_of(env))
    held_out = set(study.tune.seeds) if study.tune is not None else set()
    candidate = 0
    while len(seeds) < count:
        if candidate not in seeds and candidate not in held_out:
            seeds.append(candidate)
        candidate += 1
    return tuple(seeds)
