"""``lmpc bench NAME``: run a registered benchmark (:data:`lmpc.bench.BENCHMARKS`) and print its JSON.

``lmpc bench --list`` or ``lmpc bench`` without a name prints the registry (name and one line each).
"""

from __future__ import annotations


def register(sub) -> None:
    """Add ``lmpc bench NAME`` (run a registered benchmark, print its JSON) to the subparsers ``sub``."""
    from ..bench import names, table

    p = sub.add_parser("bench", help="run a benchmark and print its JSON (lmpc bench --list: the table)",
                       description="Run a registered benchmark and print its JSON object; `lmpc bench NAME -- "
                                   "--help` shows its options.\n\nbenchmarks:\n" + table())
    p.add_argument("name", nargs="?", default=None, help="benchmark name: " + ", ".join(names()))
    p.add_argument("args", nargs="*", help="arguments passed to the benchmark (use -- before options)")
    p.add_argument("--list", action="store_true", help="print the registered benchmarks and exit")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from ..bench import run, table

    if args.list or args.name is None:
        print(table())
        return 0
    return run(args.name, args.args)
