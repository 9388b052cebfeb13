"""How commands print results: a table for a person (see `tables`), JSON or CSV for a
script, with every field and exact numbers."""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Sequence
from enum import StrEnum
from typing import Annotated, Any

import typer


class OutputFormat(StrEnum):
    table = "table"
    json = "json"
    csv = "csv"


FormatOption = Annotated[
    OutputFormat,
    typer.Option(
        "--format",
        help="table (for a person), json or csv (for a script: every field, exact numbers).",
    ),
]


def print_records(records: Sequence[dict[str, Any]], fmt: OutputFormat, fields: list[str]) -> None:
    """Records as a JSON list of objects or as CSV with a header row, on stdout."""
    if fmt is OutputFormat.json:
        typer.echo(json.dumps(list(records), indent=2, default=str))
        return
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=fields, lineterminator="\n")
    writer.writeheader()
    for record in records:
        writer.writerow(
            {k: json.dumps(v) if isinstance(v, dict | list) else v for k, v in record.items()}
        )
    typer.echo(buffer.getvalue(), nl=False)


def number(value: float | None, digits: int = 1) -> str:
    return "-" if value is None else f"{value:.{digits}f}"
