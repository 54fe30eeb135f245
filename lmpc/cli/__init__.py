"""The ``lmpc`` command line.

Each module in this package defines ``register(subparsers)`` and adds its own subcommands; every
subcommand is a thin wrapper over a library function.  ``lmpc bench NAME`` runs a benchmark of the
registry :data:`lmpc.bench.BENCHMARKS` (``lmpc bench --list`` prints it; ``bench/NAME.py`` runs the same code).

Shared conventions (:mod:`lmpc.cli._help`): every parser shows its defaults and examples in ``--help``;
``--json`` prints only JSON on stdout (notes and progress go to stderr); ``-v``/``--quiet`` set the level of
the library's :mod:`logging` (to stderr); the exit codes are :data:`lmpc.cli._help.EXIT_CODES`; a closed
output pipe (``| head``) ends the command quietly.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import pkgutil
import sys

from ..errors import LmpcError
from ._help import LmpcParser, add_examples, exit_codes_text


def build_parser() -> argparse.ArgumentParser:
    """Return the ``lmpc`` argument parser with every subcommand registered."""
    parser = LmpcParser(
        prog="lmpc",
        description="QP-centric linearized MPC of diesel-engine NOx and soot (open reproduction of "
        "Zhang et al., ACC 2024, on the Wahlstrom-Eriksson engine model).",
        epilog=exit_codes_text() + "\n\nexamples:\n  lmpc reproduce --quick\n  lmpc run --cycle whtc --scenario B "
        "--t-start 1200 --duration 60 --json\n  lmpc COMMAND --help",
    )
    from .. import __version__

    parser.add_argument("--version", action="version", version=f"lmpc {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="more log messages on stderr (-v: debug; default: notes such as 'saved: DIR')")
    parser.add_argument("--quiet", action="store_true", help="only errors on stderr (no notes, no progress bars)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"{__name__}.{info.name}")
        module.register(sub)
    add_examples(parser)
    add_global_options(parser)
    return parser


def add_global_options(parser: argparse.ArgumentParser) -> None:
    """Accept ``-v``/``--quiet`` after the command too (``lmpc run --quiet``).

    A subcommand that does not give them leaves the top-level value (default ``SUPPRESS``).
    """
    from ._help import commands, is_leaf

    for _, sub in commands(parser):
        if not is_leaf(sub) or any(o in sub._option_string_actions for o in ("-v", "--verbose", "--quiet")):
            continue
        g = sub.add_argument_group("global options")
        g.add_argument("-v", "--verbose", action="count", default=argparse.SUPPRESS,
                       help="more log messages on stderr (-v: debug)")
        g.add_argument("--quiet", action="store_true", default=argparse.SUPPRESS,
                       help="only errors on stderr (no notes, no progress bars)")


def setup_logging(verbose: int = 0, quiet: bool = False) -> None:
    """Send the library's log records (logger ``lmpc``) to stderr at the level of ``-v``/``--quiet``."""
    level = logging.ERROR if quiet else (logging.INFO if verbose == 0 else logging.DEBUG)
    log = logging.getLogger("lmpc")
    for h in list(log.handlers):
        if getattr(h, "_lmpc_cli", False):
            log.removeHandler(h)
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("lmpc: %(levelname)s: %(name)s: %(message)s" if verbose else "lmpc: %(message)s"))
    handler._lmpc_cli = True  # type: ignore[attr-defined]
    log.addHandler(handler)
    log.setLevel(level)
    log.propagate = False


def _closed_pipe() -> int:
    """Stdout's reader went away: point stdout at /dev/null so the interpreter's final flush is silent."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):  # pragma: no cover - stdout without a file descriptor
        pass
    return 141


def main(argv: list[str] | None = None) -> int:
    """Run the ``lmpc`` command line with ``argv`` (default: ``sys.argv[1:]``); return the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    setup_logging(args.verbose, args.quiet)
    if args.quiet and hasattr(args, "no_progress"):
        args.no_progress = True
    try:
        rc = args.func(args)
        sys.stdout.flush()
    except BrokenPipeError:
        return _closed_pipe()
    except LmpcError as exc:
        print(f"lmpc: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:        # Ctrl-C: one line, exit 130 (what a finished step wrote is kept)
        print(f"\nlmpc: interrupted ({args.command})", file=sys.stderr)
        return 130
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
