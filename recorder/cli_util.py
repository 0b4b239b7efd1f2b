"""Shared plumbing of the ``recorder`` and ``replay`` command lines."""

from __future__ import annotations

import argparse
import importlib.metadata
import os
import sys
import tomllib
from collections.abc import Callable, Sequence
from pathlib import Path
from types import ModuleType

from handreplay.recorder.errors import EXIT_USER_ERROR, InputError


_CHECKOUT = Path(__file__).resolve().parents[1]


def package_version() -> str:
    """The installed distribution's version; in a source tree that is not installed, pyproject.toml's."""
    try:
        return importlib.metadata.version("handreplay")
    except importlib.metadata.PackageNotFoundError:
        pass
    try:
        with open(_CHECKOUT / "pyproject.toml", "rb") as f:
            return str(tomllib.load(f)["project"]["version"])
    except (OSError, KeyError, tomllib.TOMLDecodeError):
        return "unknown"


def build_parser(prog: str, description: str, commands: Sequence[ModuleType]) -> argparse.ArgumentParser:
    """A parser with one subcommand per module; each module has ``add_parser(subparsers)``.

    ``add_parser`` must call ``set_defaults(func=run)`` where ``run(args) -> int``.
    """
    parser = argparse.ArgumentParser(prog=prog, description=description)
    parser.add_argument("--version", action="version", version=f"{prog} (handreplay) {package_version()}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module in commands:
        module.add_parser(subparsers)
    return parser


def run_cli(parser: argparse.ArgumentParser, argv: Sequence[str] | None) -> int:
    """Parse ``argv``, run the chosen command, and turn user errors into one line and exit 2."""
    args = parser.parse_args(argv)
    func: Callable[[argparse.Namespace], int] | None = getattr(args, "func", None)
    if func is None:
        parser.print_help(sys.stderr)
        return EXIT_USER_ERROR
    try:
        return int(func(args) or 0)
    except InputError as error:
        print(f"{parser.prog}: error: {error}", file=sys.stderr)
        return EXIT_USER_ERROR
    except KeyboardInterrupt:
        print(f"{parser.prog}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # `recorder info FILE | head` closed our stdout: not an error of ours or the user's.
        # Point stdout at devnull so the interpreter's final flush does not raise again.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
