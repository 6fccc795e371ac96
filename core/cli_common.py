"""What every ``quakeloop`` command shares: its argument parser, output options, errors, paths.

One place so the commands behave alike: ``--json`` / ``--no-progress`` / ``--quiet`` / ``--verbose``
on each; negative numbers accepted as option values (``--inputs -0.3,0.2``); floats that must be
finite; output paths checked before a long computation starts; errors as one line, or as JSON
``{"error": ..., "hint": ...}`` on stdout when ``--json`` was given (exit code 2 either way).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Any, NoReturn, TypeVar, overload

from core.errors import UsageError

#: an option value that argparse would take for an option: -0.3, -1e-3, -.5, -inf, -0.3,0.2,0.5
_NEGATIVE_VALUE = re.compile(r"^-(\d|\.\d|inf\b|nan\b)", re.IGNORECASE)


def finite_float(text: str) -> float:
    """argparse type: a finite float (``nan`` and ``inf`` would poison every computation downstream)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r}: give a finite number")
    return value


def json_finite(value: object) -> object:
    """JSON has no NaN: a value that could not be computed (e.g. J with a zero passive-off response) is null."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: json_finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_finite(v) for v in value]
    return value


def int_in(lo: int, hi: int) -> Any:
    """argparse type: an integer in lo..hi (the bound is what keeps e.g. ``--pop`` from exhausting memory)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"{value} is out of range; give {lo}..{hi}")
        return value

    parse.__name__ = "integer"
    return parse


#: seeds as numpy's generators take them
seed_int = int_in(0, 2**32 - 1)


NamespaceT = TypeVar("NamespaceT")


class Parser(argparse.ArgumentParser):
    """argparse with the project's conventions.

    Errors raise ``UsageError`` (one line, exit 2 through the dispatcher) instead of exiting; ``type=float``
    means a finite float; a value that starts with ``-`` and a digit after an option that takes a value is
    that option's value, not an unknown option.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.value_options: set[str] = set()
        self.option_names: set[str] = set()
        super().__init__(*args, **kwargs)

    def add_argument(self, *args: Any, **kwargs: Any) -> argparse.Action:
        if kwargs.get("type") is float:
            kwargs["type"] = finite_float
        action = super().add_argument(*args, **kwargs)
        self.option_names.update(action.option_strings)
        if action.option_strings and action.nargs != 0:
            self.value_options.update(action.option_strings)
        return action

    def error(self, message: str) -> NoReturn:
        raise UsageError(f"{message}; see `{self.prog} --help`")

    # argparse's three signatures (typeshed's overloads), one body
    @overload
    def parse_known_args(self, args: Iterable[str] | None = None,
                         namespace: None = None) -> tuple[argparse.Namespace, list[str]]: ...

    @overload
    def parse_known_args(self, args: Iterable[str] | None, namespace: NamespaceT) -> tuple[NamespaceT, list[str]]: ...

    @overload
    def parse_known_args(self, *, namespace: NamespaceT) -> tuple[NamespaceT, list[str]]: ...

    def parse_known_args(self, args: Iterable[str] | None = None, namespace: Any = None) -> tuple[Any, list[str]]:
        argv = list(sys.argv[1:] if args is None else args)
        return super().parse_known_args(self._join_negative_values(argv), namespace)

    def _join_negative_values(self, argv: list[str]) -> list[str]:
        out: list[str] = []
        i = 0
        while i < len(argv):
            token = argv[i]
            nxt = argv[i + 1] if i + 1 < len(argv) else None
            if token in self.value_options and nxt is not None and _NEGATIVE_VALUE.match(nxt):
                out.append(f"{token}={nxt}" if token.startswith("--") else token + nxt)
                i += 2
                continue
            if token == "--":
                out += argv[i:]
                break
            out.append(token)
            i += 1
        return out


def add_output_options(parser: Parser, *, json_help: str = "print the result as JSON on stdout") -> None:
    """``--json``, ``--no-progress``, ``--quiet``, ``--verbose``: each added unless the command has it."""
    if "--json" not in parser.option_names:
        parser.add_argument("--json", action="store_true", help=json_help)
    if "--no-progress" not in parser.option_names:
        parser.add_argument("--no-progress", action="store_true", help="no progress bars or live status")
    if "--quiet" not in parser.option_names:
        parser.add_argument("-q", "--quiet", action="store_true", help="no notices on stderr; only results, errors")
    if "--verbose" not in parser.option_names:
        parser.add_argument("-v", "--verbose", action="store_true", help="developer detail (timing internals, logs)")


def show_progress(args: argparse.Namespace) -> bool:
    """Progress bars (on stderr, so also with --json): off with --no-progress or --quiet."""
    return not (getattr(args, "no_progress", False) or getattr(args, "quiet", False))


def show_live_status(args: argparse.Namespace) -> bool:
    """A status line rewritten in place: only on a terminal (in a log it would be noise), as progress allows."""
    return show_progress(args) and sys.stderr.isatty()


def notice(args: argparse.Namespace, text: str) -> None:
    """A notice ("wrote ...", a fallback taken) for a person: stderr, silent with --quiet."""
    if not getattr(args, "quiet", False):
        print(text, file=sys.stderr, flush=True)


# -- paths ------------------------------------------------------------------------------------------------
def _first_existing(p: Path) -> Path:
    p = p.absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def _check_parent(p: Path, option: str) -> None:
    anchor = _first_existing(p.parent)
    if not anchor.is_dir():
        raise UsageError(f"{option} {p}: {anchor} is not a directory; give a path under a directory")
    if not os.access(anchor, os.W_OK | os.X_OK):
        raise UsageError(f"{option} {p}: cannot write in {anchor} (permission denied); choose a writable place")


def check_output_file(path: str | Path | None, option: str) -> None:
    """Before the work: ``path`` can be written as a file (not a directory, a writable place)."""
    if path is None or str(path) == "":
        return
    p = Path(path)
    if p.is_dir():
        raise UsageError(f"{option} {p}: is a directory; give a file name")
    if p.exists() and not os.access(p, os.W_OK):
        raise UsageError(f"{option} {p}: not writable (permission denied); choose another file")
    _check_parent(p, option)


def check_output_dir(path: str | Path | None, option: str) -> None:
    """Before the work: ``path`` is, or can be created as, a writable directory."""
    if path is None or str(path) == "":
        return
    p = Path(path)
    if p.exists():
        if not p.is_dir():
            raise UsageError(f"{option} {p}: exists and is not a directory; give a directory")
        if not os.access(p, os.W_OK | os.X_OK):
            raise UsageError(f"{option} {p}: not writable (permission denied); choose another directory")
        return
    _check_parent(p, option)


def check_input_file(path: str | Path | None, option: str) -> None:
    """Before the work: ``path`` is a readable regular file."""
    if path is None:
        return
    p = Path(path)
    if not p.exists():
        raise UsageError(f"{option} {p}: no such file; check the path")
    if p.is_dir():
        raise UsageError(f"{option} {p}: is a directory; give a file")
    if not os.access(p, os.R_OK):
        raise UsageError(f"{option} {p}: not readable (permission denied); check its permissions")


# -- errors -----------------------------------------------------------------------------------------------
def split_hint(message: str, command: str) -> tuple[str, str]:
    """(error, hint): the project's messages say "what is wrong; how to fix it"."""
    head, sep, tail = message.rpartition("; ")
    if sep and tail:
        return head, tail
    return message, f"see `quakeloop {command} --help`"


def error_json(message: str, command: str) -> str:
    error, hint = split_hint(message, command)
    return json.dumps({"error": error, "hint": hint, "command": command})


def os_error_message(exc: OSError) -> str:
    """An OSError on a named path as one line: the path, the reason, what to check."""
    where = f" {exc.filename}" if exc.filename is not None else ""
    return f"cannot use{where}: {exc.strerror or exc}; check the path and its permissions"
