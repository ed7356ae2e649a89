"""The ``almpc`` command line tool.

Each sub-command lives in its own module of this package and exposes
``register(subparsers) -> None``; the module adds its parser and sets ``func`` (a callable taking
the parsed ``argparse.Namespace`` and returning an exit code). Heavy imports (torch, casadi)
happen inside ``func`` so ``almpc --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import shlex
import sys
import traceback

# Exit codes of every sub-command (documented in ``almpc --help``).
EXIT_OK = 0           # the work completed (a flight: no crash)
EXIT_FAILED = 1       # the work ran but did not complete (e.g. a flight stopped by an error)
EXIT_USAGE = 2        # bad input: one line on stderr names the argument and the expected value
EXIT_CRASHED = 3      # a flight crashed (its log, summary and plot are still written)
EXIT_INTERRUPTED = 130  # Ctrl-C: what was done is written and marked interrupted

EXIT_CODES_HELP = (
    "exit codes: 0 completed; 1 failed (the run stopped on an error, its log kept); 2 bad input "
    "(one line naming the argument); 3 a flight crashed (log, summary and plot written); "
    "130 interrupted (partial log and summary written, marked interrupted). "
    "--debug shows the traceback of an error."
)

# Sub-command modules, in the order ``almpc --help`` lists them.
COMMAND_MODULES = (
    "demo",
    "sim",
    "collect",
    "train",
    "ensemble",
    "evaluate_prediction",
    "identify",
    "fly",
    "experiment",
    "bench",
    "reproduce",
    "study",
    "fuzz",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="almpc",
        description="Active-learning MPC for quadrotors: simulate, collect, train, fly, benchmark.",
        epilog=EXIT_CODES_HELP,
    )
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error")
    from almpc import __version__

    parser.add_argument("--version", action="version", version=f"almpc {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    _keep_description_layout(sub)
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(f"almpc.cli.{name}")
        except ModuleNotFoundError as err:
            if err.name != f"almpc.cli.{name}":
                raise
            continue  # command not implemented in this build
        module.register(sub)
    return parser


def _keep_description_layout(sub) -> None:
    """Sub-command descriptions are module docstrings with examples: print them as written."""
    add_parser = sub.add_parser

    def add(name, **kwargs):
        kwargs.setdefault("formatter_class", argparse.RawDescriptionHelpFormatter)
        kwargs.setdefault("epilog", EXIT_CODES_HELP)
        return add_parser(name, **kwargs)

    sub.add_parser = add


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(argv)
    # The exact command, recorded in the provenance of every file a command writes.
    args.command_line = shlex.join(["almpc", *argv])
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        # Commands that write logs catch the interrupt themselves, write what they have, and
        # return EXIT_INTERRUPTED; this is the last resort for the others.
        if args.debug:
            traceback.print_exc()
        print(f"almpc {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except (ValueError, FileNotFoundError, IsADirectoryError, NotADirectoryError, PermissionError) as err:
        # Input errors: one clear line naming the argument; --debug adds the traceback.
        if args.debug:
            traceback.print_exc()
        message = " ".join(str(err).split()) or type(err).__name__
        print(f"almpc {args.command}: error: {message}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
