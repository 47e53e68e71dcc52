"""What a user did wrong, and the exit codes of ``ttl-drake``.

A ``UserError`` is a mistake in what the user gave us (a file, an argument, a name): the command
line prints its message as one line and exits 2, never a traceback. Anything else that escapes
is a defect of ours: it prints the traceback and exits 1, so that it gets reported.
"""

from __future__ import annotations


class UserError(ValueError):
    """A mistake in the user's input; the message names what is wrong and what to do."""


class NotFoundError(UserError, FileNotFoundError):
    """A file or a name the user gave does not exist (still a ``FileNotFoundError``)."""


EXIT_OK = 0
EXIT_INTERNAL_ERROR = 1
EXIT_INVALID_INPUT = 2
EXIT_FLIGHT_ENDED_BADLY = 3
EXIT_NO_TELEMETRY = 4
EXIT_NO_FIX = 5
EXIT_INTERRUPTED = 130  # 128 + SIGINT, as shells report it
EXIT_CLOSED_PIPE = 141  # 128 + SIGPIPE: what `head` makes any Unix tool exit with

# (code, meaning): `--help` of every command and the README's table are this one table (a test
# reads both).
EXIT_CODES = (
    (EXIT_OK, "done as planned"),
    (EXIT_INTERNAL_ERROR, "a defect of ttl_drake (the traceback is printed: please report it)"),
    (EXIT_INVALID_INPUT, "invalid input: an argument, a scenario, a recording, a video or a name"),
    (EXIT_FLIGHT_ENDED_BADLY, "fly: the flight did not end as planned (arming refused, link lost, takeover)"),
    (EXIT_NO_TELEMETRY, "fly: no autopilot heard on the MAVLink URL within --wait"),
    (EXIT_NO_FIX, "localize: the subject was never localized (the reasons are printed)"),
    (EXIT_INTERRUPTED, "interrupted (Ctrl-C); what ran so far is written (fly: in hold, exits by outcome)"),
    (EXIT_CLOSED_PIPE, "the output was closed early (e.g. `| head`)"),
)


def exit_code_table() -> str:
    """The exit codes as lines for ``--help``."""
    return "\n".join(f"  {code:<4d} {meaning}" for code, meaning in EXIT_CODES)
