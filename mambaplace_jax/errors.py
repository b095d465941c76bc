"""Errors the user can fix: the CLI and train.py print them as one line and exit with code 2.

``run_main(prog, fn)`` is the one handler both entry points share: a ``UserError``, an
``OSError`` (a disk, a folder, a link, a read-only file system) or a ``MemoryError`` becomes
``<prog>: error: <one line>`` on stderr and exit code 2; anything else is a bug and traces back.
Light on purpose (standard library only): ``mambaplace --help`` must not import JAX.
"""

from __future__ import annotations

import argparse
import re
import sys
from typing import Callable

# CSI sequences (colours, bold: "\x1b[1m"), OSC sequences (terminal titles, links) and lone ESCs.
_ANSI = re.compile(r"\x1b\[[0-?]*[ -/]*[@-~]|\x1b\][^\x07\x1b]*(?:\x07|\x1b\\)|\x1b[@-_]?")


class UserError(Exception):
    """Bad arguments, data, config or work dir; the message says what to do."""


def strip_ansi(text: str) -> str:
    """``text`` without terminal escape codes (libraries colour their messages)."""
    return _ANSI.sub("", text)


def one_line(error: BaseException | str) -> str:
    """The message on one line (some library messages span several), without escape codes."""
    return " ".join(strip_ansi(str(error)).split())


def _os_message(e: OSError) -> str:
    """``PATH: No space left on device`` rather than ``[Errno 28] No space left on device: 'PATH'``."""
    if not e.strerror:
        return one_line(e) or type(e).__name__
    names = [str(n) for n in (e.filename, e.filename2) if n is not None]
    return one_line(f"{' -> '.join(names)}: {e.strerror}" if names else e.strerror)


def user_message(error: BaseException) -> str | None:
    """The one-line message for an error the user can fix; None for a bug (let it trace back)."""
    if isinstance(error, UserError):
        return one_line(error) or type(error).__name__
    if isinstance(error, MemoryError):
        detail = one_line(error)
        return "out of memory" + (f": {detail}" if detail else "") + \
            "; free memory or use a smaller input / batch size"
    if isinstance(error, OSError):
        return _os_message(error)
    return None


def run_main(prog: str, fn: Callable[[], int | None]) -> int:
    """Run ``fn``; a user error prints ``<prog>: error: <one line>`` and returns 2."""
    try:
        return int(fn() or 0)
    except (UserError, OSError, MemoryError) as e:
        print(f"{prog}: error: {user_message(e)}", file=sys.stderr, flush=True)
        return 2


def warn(prog: str, message: str) -> None:
    """``<prog>: warning: <one line>`` on stderr."""
    print(f"{prog}: warning: {one_line(message)}", file=sys.stderr, flush=True)


class ArgumentParser(argparse.ArgumentParser):
    """argparse whose errors are one line too: ``<prog>: error: <message> (see <prog> --help)``."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {one_line(message)} (see {self.prog} --help)\n")
