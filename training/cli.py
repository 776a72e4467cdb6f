"""What the command-line tools share: argument types, the usage error, and exit codes.

Exit codes: 0 success, 1 an input that could not be used (a file, a dataset), 2 bad usage (an
argument, a folder that holds something else). Every failure is one line on stderr.
"""
from __future__ import annotations

import argparse
import math
import sys

EXIT_FAILED_INPUT = 1
EXIT_USAGE = 2


class UsageError(Exception):
    """Bad usage: reported as one line on stderr with exit code 2."""


def positive_int(text: str) -> int:
    """argparse type: an integer > 0."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {value}")
    return value


def non_negative_int(text: str) -> int:
    """argparse type: an integer >= 0."""
    value = int(text) if text.lstrip("-").isdigit() else None
    if value is None or value < 0:
        raise argparse.ArgumentTypeError(f"must be a non-negative integer, got {text!r}")
    return value


def positive_float(text: str) -> float:
    """argparse type: a finite float > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {value}")
    if math.isinf(value):
        raise argparse.ArgumentTypeError(f"must be finite, got {value}")
    return value


def fail(prog: str, err: Exception | str, code: int = EXIT_USAGE) -> int:
    """Prints "PROG: error: ERR" as one line on stderr; returns `code` for the caller to exit with."""
    print(f"{prog}: error: {str(err).splitlines()[0] if str(err) else type(err).__name__}",
          file=sys.stderr)
    return code
