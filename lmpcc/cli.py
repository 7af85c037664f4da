"""The ``lmpcc`` command line: one subcommand per command module.

Each module listed in :data:`COMMANDS` lives in :mod:`lmpcc.commands` and provides
``register(subparsers)``, which adds its parser and sets ``func`` (a callable taking the parsed
arguments and returning an exit code). Speeds are given in km/h here and converted to SI at once.
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
import threading
from typing import Sequence

from lmpcc import __version__

COMMANDS: tuple[str, ...] = (
    "compare_models",
    "simulate",
    "collect",
    "import_log",
    "sweep",
    "train",
    "evaluate_models",
    "outlier_study",
    "reproduce",
)
"""Command modules that contribute a subcommand, in the order ``--help`` lists them."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lmpcc",
        description="Learning-based MPCC for vehicle evasive manoeuvres: models, plants, controllers, studies.",
    )
    parser.add_argument("--version", action="version", version=f"lmpcc {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f"lmpcc.commands.{name}").register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 2
    from lmpcc import interrupt
    from lmpcc.io import DiskFullError

    try:
        with interrupt.raise_on_signals():
            return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError) as exc:
        # Bad input reaches the user as one line naming what is wrong, not a traceback.
        print(f"lmpcc {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except DiskFullError as exc:  # the writers left the old files as they were (lmpcc.io)
        print(f"lmpcc {args.command}: error: {exc.strerror}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as exc:  # Ctrl-C, or SIGTERM (interrupt.Interrupted), where no loop records it
        signum = getattr(exc, "signum", int(signal.SIGINT))
        print(f"lmpcc {args.command}: stopped by {interrupt.signal_name(signum)}; no output was left half-written "
              "(the output folder is the old one, or the new one whole)", file=sys.stderr)
        return interrupt.exit_code(signum)
    finally:
        if argv is None and threading.current_thread() is threading.main_thread():
            # the program (not a caller of main()) ends now: a signal during the interpreter's shutdown would
            # only print a traceback of its threading module over a finished command
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, signal.SIG_IGN)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
