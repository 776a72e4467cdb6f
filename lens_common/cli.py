"""What every command-line tool shares: the usage error and the exit codes.

Exit codes: 0 success, 1 an input that could not be used (a file, a dataset), 2 bad usage (an
argument, a folder that holds something else). Every failure is one line on stderr.
"""
from __future__ import annotations

import sys

EXIT_FAILED_INPUT = 1
EXIT_USAGE = 2


class UsageError(Exception):
    """Bad usage: reported as one line on stderr with exit code 2."""


def fail(prog: str, err: Exception | str, code: int = EXIT_USAGE) -> int:
    """Prints "PROG: error: ERR" as one line on stderr; returns `code` for the caller to exit with."""
    print(f"{prog}: error: {str(err).splitlines()[0] if str(err) else type(err).__name__}",
          file=sys.stderr)
    return code
