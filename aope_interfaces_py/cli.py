"""Command lines generated from a frozen config dataclass, so help text, types and defaults cannot drift apart.

Each field becomes one option: `screen_episodes` → `--screen-episodes`; its type gives the argument type (int,
float, str, optionally `| None`; a bool is a flag that defaults to False); `option(help=...)` gives the help text;
a field without a default is a required option. The dataclass's __post_init__ validates the values — output
paths too, with check_output_file / check_output_directory, so that a bad one stops the command before any work
starts — and the program reports its ValueError like any other bad input (one line, exit 2). `prog` is the
command's name, with or without .sh: the usage line names the script a user runs (`usage: evaluate.sh ...`), a
bad input's line the command (`evaluate: ...`).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import signal
import sys
import threading
import types
import typing
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, NoReturn, TypeVar

__all__ = [
    "check_output_directory",
    "check_output_file",
    "command_main",
    "exit_now",
    "flag_of",
    "option",
    "parse_command",
    "parse_config",
    "silence_closed_stdout",
    "stop_signals_held",
]

C = TypeVar("C")

_SCALARS = (int, float, str)


def option(default: Any = dataclasses.MISSING, *, help: str, flag: str | None = None) -> Any:
    """A config field with its command-line help (no default: a required option); `flag` replaces the flag made
    from the field name where that name cannot be a Python identifier (e.g. `--from`)."""
    return dataclasses.field(default=default, metadata={"help": help, "flag": flag})


def flag_of(spec: dataclasses.Field[Any]) -> str:
    """The command-line flag of a config field: `--` and its name with dashes, unless `option(flag=…)` names it."""
    return spec.metadata.get("flag") or "--" + spec.name.replace("_", "-")


def _scalar_type(annotation: Any, where: str) -> tuple[type, bool]:
    """(scalar type, whether None is allowed) of a field annotation."""
    if isinstance(annotation, types.UnionType) or typing.get_origin(annotation) is typing.Union:
        members = [member for member in typing.get_args(annotation) if member is not type(None)]
        if len(members) == 1 and members[0] in _SCALARS:
            return members[0], True
    elif annotation in (*_SCALARS, bool):
        return annotation, False
    raise TypeError(f"{where}: command-line fields must be bool, int, float or str (optionally | None),"
                    f" got {annotation!r}")


def parse_config(cls: type[C], argv: Sequence[str] | None, prog: str, description: str) -> C:
    """Build the parser for the dataclass `cls`, parse argv and return the config (argparse exits on bad syntax)."""
    parser = argparse.ArgumentParser(prog=prog.removesuffix(".sh") + ".sh", description=description)
    hints = typing.get_type_hints(cls)
    for spec in dataclasses.fields(cls):  # type: ignore[arg-type]
        flag = flag_of(spec)
        kind, optional = _scalar_type(hints[spec.name], f"{cls.__name__}.{spec.name}")
        help_text = spec.metadata.get("help", "")
        if kind is bool:
            parser.add_argument(flag, dest=spec.name, action="store_true", help=help_text)
        elif spec.default is dataclasses.MISSING:
            parser.add_argument(flag, dest=spec.name, type=kind, required=True, help=help_text)
        else:
            shown = "" if optional and spec.default is None else f" (default {spec.default})"
            parser.add_argument(flag, dest=spec.name, type=kind, default=spec.default, help=help_text + shown)
    return cls(**vars(parser.parse_args(argv)))


def parse_command(cls: type[C], argv: Sequence[str] | None, prog: str, doc: str) -> C | None:
    """parse_config for a program's main(): argv None means sys.argv[1:], the description is the first paragraph
    of `doc`; a bad value is printed as one line `<prog>: <error>` and gives None (main then returns 2)."""
    try:
        return parse_config(cls, sys.argv[1:] if argv is None else argv, prog, doc.split("\n\n")[0])
    except ValueError as error:
        _report(prog, error)
        return None


def _report(prog: str, error: Exception) -> None:
    """The one line of a bad input: `<prog>: <error>` on stderr (prog without .sh)."""
    print(f"{prog.removesuffix('.sh')}: {error}", file=sys.stderr)


def command_main(cls: type[C], prog: str, doc: str, run: Callable[[C, list[str]], int],
                 errors: tuple[type[Exception], ...] = ()) -> Callable[[Sequence[str] | None], int]:
    """A program's main(argv=None): argv (None: sys.argv[1:]) parsed into `cls` by parse_command — a bad value is
    one line and exit 2 — then run(config, argv), whose code it returns (argv: for the provenance); an error of
    one of the `errors` types that run raises (bad input found while working) is reported the same way."""
    def main(argv: Sequence[str] | None = None) -> int:
        arguments = list(sys.argv[1:] if argv is None else argv)
        config = parse_command(cls, arguments, prog, doc)
        if config is None:
            return 2
        try:
            return run(config, arguments)
        except errors as error:
            _report(prog, error)
            return 2
    return main


def check_output_file(flag: str, path: str | None) -> None:
    """A file the command writes (often only at its end): not a directory, and its directory exists. ValueError
    naming the flag and the value; None (not asked for) passes."""
    if path is None:
        return
    target = Path(path)
    if target.is_dir():
        raise ValueError(f"{flag} {path}: is a directory, expected the file to write")
    if not target.parent.is_dir():
        raise ValueError(f"{flag} {path}: {target.parent} is not an existing directory")


def check_output_directory(flag: str, path: str | None, new: bool = False) -> None:
    """A directory the command writes into, created with its parents when missing: it and its nearest existing
    ancestor are directories; `new` (a bag): missing or empty. ValueError naming the flag and the value."""
    if path is None:
        return
    target = Path(path)
    ancestor = next(a for a in (target.absolute(), *target.absolute().parents) if a.exists())
    if not ancestor.is_dir():
        raise ValueError(f"{flag} {path}: {ancestor} is a file, expected a directory")
    if new and target.is_dir() and any(target.iterdir()):
        raise ValueError(f"{flag} {path}: the directory is not empty (a bag is written into a new directory)")


def silence_closed_stdout() -> None:
    """After a BrokenPipeError on stdout (its reader, e.g. `| head`, has gone): send the rest to /dev/null, so
    that Python's flush at exit raises no second error."""
    os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())


@contextlib.contextmanager
def stop_signals_held() -> Iterator[None]:
    """SIGINT and SIGTERM wait while the block runs: their Python handlers (a KeyboardInterrupt, say) run when it
    ends, so that what it writes or starts is done whole. Only the main thread runs handlers; elsewhere a no-op."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    received: list[tuple[int, Any]] = []
    held = {number: handler for number in (signal.SIGINT, signal.SIGTERM)
            if callable(handler := signal.getsignal(number))}
    for number in held:
        signal.signal(number, lambda number, frame: received.append((number, frame)))
    try:
        yield
    finally:
        for number, handler in held.items():
            signal.signal(number, handler)
        for number, frame in received[:1]:
            held[number](number, frame)


def exit_now(code: int) -> NoReturn:
    """End the process with `code` once main() has finished and closed everything it wrote (a program's
    `raise SystemExit(main())` stand-in): the interpreter's teardown of the loaded extension modules takes 0.1 s
    and more (measured), which a user or a supervisor waits for."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
