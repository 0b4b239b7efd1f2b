"""Shared plumbing of the ``recorder`` and ``replay`` command lines, and the arguments every model-file command shares."""

from __future__ import annotations

import argparse
import importlib
import importlib.metadata
import os
import sys
import tomllib
from collections.abc import Callable, Sequence
from pathlib import Path
from types import ModuleType

from handreplay.common import signals
from handreplay.common.errors import EXIT_USER_ERROR, InputError
from handreplay.common.inputs import check_regular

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


def cli_main(prog: str, description: str, package: str, commands: Sequence[str], argv: Sequence[str] | None) -> int:
    """A CLI's ``main``: signals first (``common.signals``), then the command modules
    ``package.NAME`` imported, parsed and run. An interrupt at any point, the imports' seconds
    included, is one line and exit 130 (SIGINT) or 143 (SIGTERM)."""
    signals.install()
    # Rerun's native logger would print its own lines for what our one line already says (a full disk,
    # a viewer that does not answer); RUST_LOG=warn (or any level) brings them back.
    os.environ.setdefault("RUST_LOG", "off")
    try:
        modules = [importlib.import_module(f"{package}.{name}") for name in commands]
        parser = build_parser(prog, description, modules)
        code = run_cli(parser, argv)
    except (signals.Interrupted, KeyboardInterrupt) as error:
        code = _interrupted(prog, error)
    finally:
        if argv is None:  # the console script: nothing to clean up any more, a late signal just ends it
            signals.exit_quietly_on_signals()
        else:  # in-process callers (tests, notebooks) get Python's defaults back
            signals.restore()
    if argv is None and signals.hard_exit_requested():  # with a thread that never ends
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


def _interrupted(prog: str, error: BaseException) -> int:
    name, code = (error.name, error.exit_code) if isinstance(error, signals.Interrupted) else ("SIGINT", 130)
    print(f"{prog}: interrupted ({name}); unfinished outputs were not written, their temporary files removed",
          file=sys.stderr)
    return code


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
    except (signals.Interrupted, KeyboardInterrupt) as error:
        return _interrupted(parser.prog, error)
    except BrokenPipeError:
        # `recorder info FILE | head` closed our stdout: not an error of ours or the user's.
        # Point stdout at devnull so the interpreter's final flush does not raise again.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


# --- what the commands that learn a model file share (``replay train``, ``train-shape``, ``calibrate``)

SHOWN = 5
"""Training recordings a model file's summary lists (``--info --full`` lists all)."""


def add_model_file_arguments(p: argparse.ArgumentParser, what: str, metavar: str = "FILE") -> None:
    """``--code-version``, ``--force``, ``--info METAVAR`` and ``--full`` for a command writing a ``what``."""
    p.add_argument("--code-version", metavar="TEXT",
                   help="record TEXT as the code version instead of the package version and git commit "
                        "(to rebuild a bundled file byte-identically at another commit)")
    p.add_argument("--force", action="store_true", help="overwrite an existing output file")
    p.add_argument("--info", type=Path, metavar=metavar, help=f"print a summary of a {what} and exit")
    p.add_argument("--full", action="store_true", help=f"list every training recording (default: the first {SHOWN})")


def show_info(args: argparse.Namespace, what: str, metavar: str,
              summary: Callable[[Path, int | None], Sequence[str]]) -> bool:
    """``--info``: print ``summary(path, max_training)`` of the file and return True; else check that ``--out`` is
    given and return False. ``summary`` imports what it needs, so that the checks answer before numpy loads."""
    if args.info is None:
        if args.out is None:
            raise InputError(f"--out {metavar} is required (or --info {metavar})")
        return False
    if args.recordings or args.out is not None:
        raise InputError("--info takes no recordings and no --out")
    if not args.info.exists():
        raise InputError(f"no such {what}", args.info)
    check_regular(args.info, what)
    for line in summary(args.info, None if args.full else SHOWN):
        print(line)
    return True
