"""What every command module shares: its parser, the --json and --db options, the output."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path

from db.store import DB_ENV, DEFAULT_DB

Arguments = Callable[[argparse.ArgumentParser], None]
Handler = Callable[[argparse.Namespace], int]


class Command(argparse.ArgumentParser):
    """A command's parser that adds its arguments the first time it parses or prints help: the
    whole command line is built without importing any command's dependencies (OpenCV, ZeroMQ)."""

    def __init__(self, *args, arguments: Arguments | None = None, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._arguments = arguments

    def _add_arguments(self) -> None:
        if self._arguments is not None:
            add, self._arguments = self._arguments, None
            add(self)

    def parse_known_args(self, args=None, namespace=None):
        self._add_arguments()
        return super().parse_known_args(args, namespace)

    def format_usage(self) -> str:
        self._add_arguments()
        return super().format_usage()

    def format_help(self) -> str:
        self._add_arguments()
        return super().format_help()


def add_json(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print machine-readable JSON")


def add_store(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--db", metavar="PATH", help=f"the SQLite store (default ${DB_ENV}, else ./{DEFAULT_DB})"
    )


def command(
    sub: argparse._SubParsersAction,
    name: str,
    help_: str,
    arguments: Arguments | None,
    handler: Handler,
    *,
    store: bool = False,
) -> None:
    """Adds command `name`: --json, --db when it uses the store, then what `arguments` adds (its
    description too) when the command is used."""
    parser = sub.add_parser(name, help=help_, arguments=arguments)
    add_json(parser)
    if store:
        add_store(parser)
    parser.set_defaults(func=handler)


def positive(text: str) -> float:
    """An argparse type: a finite number above zero."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: '{text}'") from None
    if not (value > 0 and value < float("inf")):
        raise argparse.ArgumentTypeError(f"must be above zero, got {text}")
    return value


def port_number(text: str) -> int:
    """An argparse type: a TCP/UDP port, 0 (any free one) to 65535."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: '{text}'") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"a port is 0 to 65535, got {text}")
    return value


def emit(args: argparse.Namespace, data: object, text: str) -> None:
    """Prints `text`, or `data` as JSON with --json."""
    if getattr(args, "json", False):
        print(json.dumps(data, indent=1, default=_json_default))
    else:
        print(text)


def _json_default(o: object) -> object:
    if hasattr(o, "tolist"):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(type(o).__name__)


@contextmanager
def progress(enabled: bool):
    """A progress bar on a terminal (stderr); a no-op callback elsewhere."""
    if not enabled or not sys.stderr.isatty():
        yield lambda label, done, total: None
        return
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

    with Progress(
        "[progress.description]{task.description}",
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        transient=True,
    ) as bar:
        tasks: dict[str, int] = {}

        def update(label: str, done: int, total: int) -> None:
            if label not in tasks:
                tasks[label] = bar.add_task(label, total=total or None)
            bar.update(tasks[label], completed=done)

        yield update


@contextmanager
def fraction_progress(enabled: bool, what: str):
    """A progress bar for work that reports progress(fraction, text); a no-op elsewhere."""
    if not enabled or not sys.stderr.isatty():
        yield lambda fraction, text: None
        return
    from rich.progress import BarColumn, Progress, TaskProgressColumn, TimeRemainingColumn

    with Progress(
        "[progress.description]{task.description}",
        BarColumn(),
        TaskProgressColumn(),
        TimeRemainingColumn(),
        "{task.fields[text]}",
        transient=True,
    ) as bar:
        task = bar.add_task(what, total=1.0, text="")

        def update(fraction: float, text: str) -> None:
            bar.update(task, completed=fraction, text=text)

        yield update
