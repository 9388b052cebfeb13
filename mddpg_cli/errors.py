"""The one exception family of mddpg: a message a user can act on.

Library code raises these; only the CLI turns them into a line on stderr and an
exit code.
"""


class MddpgError(Exception):
    """A user-facing error: the message names the problem and the fix."""


class DivergedError(MddpgError):
    """Training produced a non-finite loss, parameter or action."""
