"""Regenerate every shipped study report into a temporary folder and compare it with the
shipped one: a report that the code would now write differently is stale. Also checks
that reading the shipped databases leaves the tree as it was (no -wal/-shm files, no
database changed).

    python experiments/check_reports.py            # every shipped report
    python experiments/check_reports.py --study experiments/sparse/sparse.toml

Exit status 1 names each stale report and the first line that differs. The summary the
command prints (to a pipe here) must be report.md's Summary section as it is. The frame strip
(a figure that re-simulates stored policies) is skipped: the comparison is of report.md
and report.json, which are read from stored data only.
"""

from __future__ import annotations

import argparse
import difflib
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

HERE = Path(__file__).resolve().parent
STUDIES = [
    HERE / "paper" / "paper.toml",
    HERE / "sparse" / "sparse.toml",
    HERE / "paper" / "adapt_every.toml",
    HERE / "halfcheetah_256.toml",
    HERE / "bf16.toml",
    HERE / "bf16_parts.toml",
    HERE / "learning.toml",
]
COMPARED = ("report.md", "report.json")


def snapshot(folder: Path) -> dict[str, tuple[int, int]]:
    """Every file under `folder` with its size and modification time."""
    return {
        str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns)
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def shipped_out(study: Path) -> Path:
    out = tomllib.loads(study.read_text()).get("report", {}).get("out", ".")
    return (study.parent / out).resolve()


def check(study: Path) -> list[str]:
    """The problems of one study's shipped report (empty: it is current)."""
    before = snapshot(study.parent)
    with tempfile.TemporaryDirectory() as tmp:
        done = subprocess.run(
            [sys.executable, "-m", "mddpg_cli.cli", "study", "report", str(study),
             "--out", tmp, "--no-frames"],
            capture_output=True, text=True, check=False,
        )  # fmt: skip
        if done.returncode != 0:
            return [f"{study}: `study report` failed: {done.stderr.strip()}"]
        problems = []
        text = (Path(tmp) / "report.md").read_text()
        summary = "## Summary" + text.split("## Summary", 1)[1].split("\n## ", 1)[0]
        if done.stdout != summary.rstrip("\n") + "\n":  # printed as is off a terminal
            problems.append(f"{study}: the printed summary is not report.md's Summary")
        for name in COMPARED:
            shipped = (shipped_out(study) / name).read_text().splitlines()
            fresh = (Path(tmp) / name).read_text().splitlines()
            if shipped != fresh:
                diff = difflib.unified_diff(
                    shipped, fresh, "shipped", "regenerated", n=0, lineterm=""
                )
                first = next((line for line in list(diff)[2:] if line[:1] in "+-"), "")
                problems.append(f"{study}: {name} is stale; first difference: {first[:200]}")
    after = snapshot(study.parent)
    if after != before:
        changed = sorted(set(after.items()) ^ set(before.items()))
        names = sorted({name for name, _ in changed})
        problems.append(f"{study}: reading the databases changed the tree: {', '.join(names)}")
    return problems


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--study", type=Path, action="append", help="a study file (repeatable)")
    args = parser.parse_args()
    problems = []
    for study in args.study or STUDIES:
        found = check(study.resolve())
        print(f"{study}: {'stale' if found else 'current'}", flush=True)
        problems += found
    for line in problems:
        print(line, file=sys.stderr)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
