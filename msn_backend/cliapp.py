"""What every command of ``msn-backend`` and ``msn-frontend`` does around its work: logging with timestamps and
levels, one line for every error that says what to do, and one set of exit codes (0 done, 1 failed, 2 usage or
config, 130 interrupted). A traceback only with ``-v``: a user needs the reason, a developer the stack.
"""

from __future__ import annotations

import argparse
import errno
import logging
import sys
import time
import traceback
from collections.abc import Callable

from msn_backend.errors import first_line

EXIT_OK, EXIT_FAILURE, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130
OURS = ("msn_backend", "frontends", "factors")
"""Our loggers speak at INFO; everyone else's (numexpr, matplotlib, rerun, ...) only at WARNING unless ``-v``."""


def add_verbosity(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("-v", "--verbose", action="store_true", help="debug logging, third-party logs and tracebacks")
    g.add_argument("-q", "--quiet", action="store_true", help="errors only")


def setup_logging(verbose: bool = False, quiet: bool = False) -> None:
    ours = logging.DEBUG if verbose else logging.ERROR if quiet else logging.INFO
    logging.basicConfig(
        level=logging.DEBUG if verbose else max(ours, logging.WARNING),
        format="%(asctime)s.%(msecs)03d %(levelname)s %(name)s: %(message)s", datefmt="%H:%M:%S", force=True,
    )  # fmt: skip
    for name in OURS:
        logging.getLogger(name).setLevel(ours)


def explain(exc: BaseException) -> tuple[int, str]:
    """(exit code, one line) for an error that ends a command."""
    from msn_backend.config import ConfigError

    if isinstance(exc, KeyboardInterrupt):
        return EXIT_INTERRUPTED, "interrupted"
    if isinstance(exc, ConfigError):
        return EXIT_USAGE, f"config error: {exc}"
    if isinstance(exc, PermissionError):
        where = f" {exc.filename}" if exc.filename else ""
        return EXIT_FAILURE, f"error: permission denied:{where} (check who owns it, or choose another path)"
    if isinstance(exc, OSError) and exc.errno == errno.ENOSPC:
        where = f" writing {exc.filename}" if exc.filename else ""
        return EXIT_FAILURE, f"error: the disk is full{where}: free some space, then resume the session"
    text = first_line(exc)
    if "Address already in use" in text:
        return EXIT_FAILURE, f"error: {text} (another backend runs there: stop it or give another --listen)"
    if isinstance(exc, (ValueError, RuntimeError, LookupError, OSError)) or type(exc).__module__ == "zenoh":
        return EXIT_FAILURE, f"error: {text}"
    return EXIT_FAILURE, f"internal error: {type(exc).__name__}: {text} (run with -v for the traceback)"


def run(func: Callable[[argparse.Namespace], int], args: argparse.Namespace) -> int:
    """``func(args)`` with every error turned into one line and an exit code (see :func:`explain`)."""
    try:
        return func(args)
    except SystemExit:
        raise
    except BaseException as exc:  # noqa: BLE001 - the one place where any error becomes an exit code
        if getattr(args, "verbose", False) and not isinstance(exc, KeyboardInterrupt):
            traceback.print_exc()
        code, line = explain(exc)
        print(line, file=sys.stderr)
        return code


class ProgressLine:
    """Progress on stderr: a Rich bar on a terminal; elsewhere (systemd, CI, a pipe) a log line every few
    seconds and one at the end, so a long replay is never silent."""

    def __init__(self, label: str, every_s: float = 5.0):
        self.label, self.every_s = label, every_s
        self._bar = self._task = None
        self._last = 0.0
        self._done = self._total = 0
        if sys.stderr.isatty():
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self._bar = Progress(TextColumn(label), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                                 console=Console(stderr=True), transient=True)  # fmt: skip
            self._task = self._bar.add_task(label, total=None)

    def __enter__(self) -> ProgressLine:
        if self._bar is not None:
            self._bar.__enter__()
        self._t0 = time.monotonic()
        return self

    def __call__(self, done: int, total: int) -> None:
        self._done, self._total = done, total
        if self._bar is not None:
            if done % 100 == 0 or done == total:
                self._bar.update(self._task, completed=done, total=total)
            return
        now = time.monotonic()
        if now - self._last >= self.every_s and done < total:
            self._last = now
            print(f"{self.label}: {done} / {total} ({100.0 * done / max(total, 1):.0f}%)", file=sys.stderr, flush=True)

    def __exit__(self, *exc) -> None:
        if self._bar is not None:
            self._bar.__exit__(*exc)
        elif exc[0] is None and self._total:
            took = time.monotonic() - self._t0
            print(f"{self.label}: {self._done} / {self._total} in {took:.1f} s", file=sys.stderr, flush=True)
