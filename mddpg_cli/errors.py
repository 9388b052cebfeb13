"""The one exception family of mddpg: a message a user can act on.

Library code raises these; only the CLI turns them into a line on stderr and an
exit code.
"""

from __future__ import annotations

from typing import Any


class MddpgError(Exception):
    """A user-facing error: the message names the problem and the fix."""


def still_running(run: Any) -> MddpgError:
    """The one refusal of a stored run that is training (`run`: its row) by a command
    that would train it too: `train --resume`, `compare --resume`, `study run`, `study
    tune`."""
    group = f" of group {run.group_name!r}" if run.group_name else ""
    return MddpgError(
        f"run {run.id}{group} is still running (pid {run.pid} on {run.host}); wait for it "
        "or stop it first."
    )


class DivergedError(MddpgError):
    """Training produced a non-finite loss, parameter or action."""
