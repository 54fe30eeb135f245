"""The ``lmpc`` command line.

Each module in this package defines ``register(subparsers)`` and adds its own subcommands; every
subcommand is a thin wrapper over a library function.  ``lmpc bench NAME`` runs the benchmark module
``lmpc.studies.bench_NAME`` (the same code as ``bench/NAME.py``).
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

from ..errors import LmpcError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lmpc",
        description="QP-centric linearized MPC of diesel-engine NOx and soot (open reproduction of "
        "Zhang et al., ACC 2024, on the Wahlstrom-Eriksson engine model).",
    )
    from .. import __version__

    parser.add_argument("--version", action="version", version=f"lmpc {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"{__name__}.{info.name}")
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        rc = args.func(args)
    except LmpcError as exc:
        print(f"lmpc: error: {exc}", file=sys.stderr)
        return 2
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
