"""The `rsdfm` command: one entry point, one subcommand per job.

Each stage of the data flow owns its subcommands in a `commands` module that exposes
``register(subparsers)``. Those modules import only the standard library at import time, so that
`rsdfm decode` does not pay for importing torch; heavy imports happen inside the handlers.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
from collections.abc import Sequence

from rsdfm import __version__
from rsdfm.errors import RsdfmError, UsageError

# Modules that register subcommands, in the order they appear in `rsdfm --help`.
COMMAND_MODULES = (
    "rsdfm.codec.commands",
    "rsdfm.sim.commands",
    "rsdfm.data.commands",
    "rsdfm.train.commands",
    "rsdfm.deploy.commands",
    "rsdfm.session.commands",
    "rsdfm.swarm.commands",
    "rsdfm.benchmark.commands",
    "rsdfm.bench.commands",
)

# Exit statuses (docs/design.md §17): a usage mistake, and bad input (a missing, corrupt or malformed file).
EXIT_USAGE, EXIT_INPUT = 2, 3


class _Parser(argparse.ArgumentParser):
    """argparse with the project's exit status for usage mistakes (2) and one-line messages."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="rsdfm",
        description="RS-DFM multi-UAV collaborative perception: simulate data, train and evaluate the model, "
        "run and replay recorded collaboration sessions, and encode, decode and inspect wire messages.",
    )
    parser.add_argument("--version", action="version", version=f"rsdfm {__version__}")
    subparsers = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(subparsers)
    return parser


class _NoticeLines(logging.Handler):
    """What a stage's logger says at INFO (the data loader: the tables it read, what it inferred) as
    ``rsdfm COMMAND: line`` on stderr, each distinct line once per command, unless ``--quiet``."""

    def __init__(self, command: str) -> None:
        super().__init__(logging.INFO)
        self.command = command
        self.said: set[str] = set()

    def emit(self, record: logging.LogRecord) -> None:
        line = record.getMessage()
        if line not in self.said:
            self.said.add(line)
            print(f"rsdfm {self.command}: {line}", file=sys.stderr)


# The loggers whose INFO lines a command prints.
NOTICE_LOGGERS = ("rsdfm.data",)


def main(argv: Sequence[str] | None = None) -> int:
    """Run one subcommand; user mistakes become one line on stderr and exit 2 or 3."""
    args = build_parser().parse_args(argv)
    notices = _NoticeLines(args.command)
    loggers = [logging.getLogger(name) for name in NOTICE_LOGGERS]
    if not getattr(args, "quiet", False):
        for logger in loggers:
            logger.setLevel(logging.INFO)
            logger.addHandler(notices)
    try:
        status = args.handler(args)
    except BrokenPipeError:
        # A downstream `head` closed the pipe: not an error of ours. Point stdout at /dev/null so that
        # the interpreter's final flush does not raise again.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except RsdfmError as exc:
        return _report(args, str(exc), EXIT_USAGE if isinstance(exc, UsageError) else EXIT_INPUT)
    except OSError as exc:  # an unreadable input or an unwritable output path
        where = f"{exc.filename}: " if exc.filename else ""
        return _report(args, f"{where}{exc.strerror or exc}", EXIT_INPUT)
    except KeyboardInterrupt:
        print(f"rsdfm {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        # A corrupt message or recording that no handler put in context. The extension is looked up
        # only here, so that `rsdfm --help` works before it is built.
        codec_error = getattr(sys.modules.get("rsdfm._codec"), "CodecError", None)
        if codec_error is None or not isinstance(exc, codec_error):
            raise
        return _report(args, f"{type(exc).__name__}: {exc}", EXIT_INPUT)
    finally:
        for logger in loggers:
            logger.removeHandler(notices)
    return int(status or 0)


def _report(args: argparse.Namespace, message: str, status: int) -> int:
    """One line on stderr, the error's first line only (a user's mistake is never a traceback)."""
    first_line = message.strip().splitlines()[0] if message.strip() else "failed"
    print(f"rsdfm {args.command}: error: {first_line}", file=sys.stderr)
    return status


if __name__ == "__main__":
    sys.exit(main())
