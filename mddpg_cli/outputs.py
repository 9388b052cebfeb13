"""Checks on files the commands write (figures, videos, exports), before any work."""

from __future__ import annotations

import re
from pathlib import Path

from mddpg_cli.errors import MddpgError


def check_output_file(path: Path, flag: str, suffixes: tuple[str, ...]) -> None:
    """The path must end in one of `suffixes` and sit in an existing directory."""
    if path.suffix.lower() not in suffixes:
        raise MddpgError(f"{flag} {path} has an unknown suffix; use {' or '.join(suffixes)}.")
    if not path.parent.exists():
        raise MddpgError(f"the directory of {flag} {path} does not exist; create {path.parent}.")


def file_name(text: str) -> str:
    """`text` (a group name) as one file name: every run of characters other than
    letters, digits, `.`, `_` and `-` (a `/`, a space, `<`) becomes one `_`."""
    return re.sub(r"[^\w.-]+", "_", text)
