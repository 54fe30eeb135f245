"""``lmpc bench NAME``: run the benchmark ``lmpc.studies.bench_NAME`` and print its JSON."""

from __future__ import annotations

import importlib
import pkgutil

from ..errors import ConfigurationError


def available() -> list[str]:
    from .. import studies

    return sorted(m.name[len("bench_"):] for m in pkgutil.iter_modules(studies.__path__)
                  if m.name.startswith("bench_"))


def register(sub) -> None:
    p = sub.add_parser("bench", help="run a benchmark and print its JSON (see bench/)")
    p.add_argument("name", help="benchmark name: " + ", ".join(available()))
    p.add_argument("args", nargs="*", help="arguments passed to the benchmark (use -- before options)")
    p.set_defaults(func=_run)


def _run(args) -> int:
    names = available()
    name = args.name.replace("-", "_")       # "airpath-steps" runs bench_airpath_steps
    if name not in names:
        raise ConfigurationError(f"unknown benchmark {args.name!r}; expected one of {names} "
                                 "(a hyphen may stand for an underscore)")
    module = importlib.import_module(f"lmpc.studies.bench_{name}")
    return int(module.main(args.args) or 0)
