"""The command line's one error convention (SPEC §8), shared by every command:

- exit 0: done; exit 1: done, and the evaluation's gate failed (`evaluate --gate`), so that CI
  tells a verdict from a breakage;
- exit 2 and one line `harvest: error: ...` on stderr: anything a person can fix: a usage error
  (argparse), or a HarvestError, which every command raises for bad input (the core's errors,
  and the command's own, such as a file that cannot be written);
- exit 2 and one line `harvest: internal error: TYPE: ...`: anything else, a bug. SPEC §8 gives
  every error exit 2; 1 stays the gate's. With HARVEST_DEBUG set, the traceback is printed too.
"""

from __future__ import annotations

import argparse
import os
import sys
import traceback
from collections.abc import Callable
from typing import Any, NoReturn

from harvest_core.errors import HarvestError

EXIT_OK = 0
EXIT_GATE_FAILED = 1
EXIT_ERROR = 2
DEBUG_VARIABLE = "HARVEST_DEBUG"


class OneLineParser(argparse.ArgumentParser):
    """Usage errors as one line, pointing at the help; sub-parsers inherit it."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_ERROR, f"{self.prog}: error: {message} (see `{self.prog} --help`)\n")


def integer_at_least(low: int) -> Callable[[str], int]:
    """An argparse `type`: a whole number >= low, also written as 3e6 (a step count reads better
    so); anything else is a usage error that names the value."""

    def parse(text: str) -> int:
        number: int | float
        try:
            number = int(text)  # exact, however large
        except ValueError:
            try:
                number = float(text)
            except ValueError:
                raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if (isinstance(number, float) and not number.is_integer()) or number < low:  # 2.5, inf, nan
            raise argparse.ArgumentTypeError(f"must be an integer >= {low}: {text!r}")
        return int(number)

    return parse


def one_line(message: object) -> str:
    """A message on one line, whatever it holds: a person reads it, a CI log greps it."""
    return " ".join(str(message).split())


def run_command(command: Callable[[Any], int | None], args: Any) -> int:
    """Run one command's function; its errors become the exit status and line above."""
    try:
        return int(command(args) or EXIT_OK)
    except HarvestError as exc:
        print(f"harvest: error: {one_line(exc)}", file=sys.stderr)
    except KeyboardInterrupt:
        print("harvest: interrupted", file=sys.stderr)
    except BrokenPipeError:  # `harvest ... | head`: the reader has gone; nothing to say
        pass
    except Exception as exc:  # noqa: BLE001 - the CLI promises one line, never a bare traceback
        if os.environ.get(DEBUG_VARIABLE):
            traceback.print_exc()
        hint = "" if os.environ.get(DEBUG_VARIABLE) else f" (set {DEBUG_VARIABLE}=1 for a traceback)"
        print(f"harvest: internal error: {type(exc).__name__}: {one_line(exc)}{hint}", file=sys.stderr)
    return EXIT_ERROR
