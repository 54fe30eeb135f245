"""What every ``lmpc`` command shares.

The help layout (defaults shown), examples, exit codes, and the reference pages generated from the parser
(``docs/cli.md`` and the README's command table).

``python -m lmpc.cli._reference --readme`` rewrites the command table of ``README.md`` between its markers;
``python -m lmpc.cli._reference`` prints the CLI reference (the docs build renders it through ``docs/hooks.py``).
"""

from __future__ import annotations

import argparse
import re
from collections.abc import Iterator
from pathlib import Path

#: The exit codes of every ``lmpc`` command.
EXIT_CODES: dict[int, str] = {
    0: "success",
    1: "the command ran but its check failed (e.g. `lmpc plant validate` with a failing check)",
    2: "bad usage or input: unknown option, bad value, missing or malformed file (one line on stderr)",
    130: "interrupted (Ctrl-C)",
    141: "the reader of the output went away (closed pipe, e.g. `| head`); the output was cut short",
}

#: Examples shown at the end of each command's ``--help`` (keyed by the command path).
EXAMPLES: dict[str, list[str]] = {
    "run": ["lmpc run --cycle whtc --scenario B --t-start 1200 --duration 60",
            "lmpc run case.toml --variant ipopt --json | jq .metrics",
            "lmpc run --cycle case-study --scenario baseline --out out/run-baseline",
            "lmpc run --cycle whtc --t-start 100 --duration 30 --estimator ekf   # from production sensors"],
    "realtime": ["lmpc realtime --cycle whtc --scenario B --t-start 1200 --duration 20",
                 "lmpc realtime my-case.toml --speedup 2 --json",
                 "lmpc realtime --cycle case-study --search --json"],
    "airpath run": ["lmpc airpath run --cycle case-study --solver osqp",
                    "lmpc airpath run --cycle whtc --t-start 1200 --duration 30 --plot airpath.png"],
    "reproduce": ["lmpc reproduce --quick", "lmpc reproduce --case case.toml --out out/my-case",
                  "lmpc reproduce --cycles case-study,whtc --variant ipopt"],
    "case schema": ["lmpc case schema > case.schema.json"],
    "case show": ["lmpc case show B", "lmpc case show my-case.toml --json"],
    "cycle show": ["lmpc cycle show whtc", "lmpc cycle show whtc --json | jq .duration_s",
                   "lmpc cycle show my-cycle.csv --plot cycle.png"],
    "plant validate": ["lmpc plant validate", "lmpc plant validate --group steady --json"],
    "plant steady": ["lmpc plant steady --speed 1500 --fuel 120 --egr 30 --vgt 60"],
    "data generate": ["lmpc data generate --out dyno-data --seed 0", "lmpc data generate --tiny --json"],
    "models train": ["lmpc models train --tiny --out models-tiny", "lmpc models train --data my-dyno.parquet",
                     "lmpc models train --steady-points 1000 --transient-s 1200 --out models-1x"],
    "models report": ["lmpc models report", "lmpc models report --models models-trained --json"],
    "bench": ["lmpc bench --list", "lmpc bench qp", "lmpc bench solvers -- --cycles case-study --no-cold"],
    "diagnose": ["lmpc diagnose --quick", "lmpc diagnose --models models-trained --json --out diagnosis.json"],
    "study solvers": ["lmpc study solvers --cycles case-study --no-cold --out out/solvers"],
    "study tradeoff": ["lmpc study tradeoff --variants rti sqp --horizons 10 20 --out out/tradeoff"],
    "study seeds": ["lmpc study seeds --models models-seed1 models-seed2 --out out/seeds",
                    "lmpc study seeds --runs out/reproduce out/seeds/seed-1 --labels seed-0 seed-1 --out out/seeds"],
    "study fnn-data": ["lmpc study fnn-data --extra-seeds 1 2 3 --out out/fnn-data",
                       "lmpc study fnn-data --tiny --extra-seeds 1 --no-sign"],
}

_DEFAULT_RE = re.compile(r"\(default[: ]", re.IGNORECASE)


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Keeps the description/epilog layout and appends ``(default: X)`` to each option with a default."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "%(default)" in text or _DEFAULT_RE.search(text):
            return text
        d = action.default
        if d is argparse.SUPPRESS or d is None or d is False or isinstance(action, argparse._HelpAction):
            return text
        if action.option_strings or action.nargs in (argparse.OPTIONAL, argparse.ZERO_OR_MORE):
            shown = " ".join(map(str, d)) if isinstance(d, list | tuple) else str(d)
            text = (text + " " if text else "") + "(default: " + shown.replace("%", "%%") + ")"
        return text


class LmpcParser(argparse.ArgumentParser):
    """The parser class of every ``lmpc`` command (and its subcommands)."""

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)


def commands(parser: argparse.ArgumentParser, path: str = "") -> Iterator[tuple[str, argparse.ArgumentParser]]:
    """Every command below ``parser`` as ``("airpath run", parser)``, depth first, leaves and groups."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                full = f"{path} {name}".strip()
                yield full, sub
                yield from commands(sub, full)


def is_leaf(parser: argparse.ArgumentParser) -> bool:
    return not any(isinstance(a, argparse._SubParsersAction) for a in parser._actions)


def exit_codes_text() -> str:
    return "exit codes:\n" + "\n".join(f"  {k:<4} {v.replace('`', '')}" for k, v in EXIT_CODES.items())


def add_examples(parser: argparse.ArgumentParser) -> None:
    """Append the examples of :data:`EXAMPLES` to each command's help (unless it set an epilog itself)."""
    for path, sub in commands(parser):
        ex = EXAMPLES.get(path)
        if ex and not sub.epilog:
            sub.epilog = "examples:\n" + "\n".join(f"  {e}" for e in ex)


def _help_of(parser: argparse.ArgumentParser, name: str) -> str:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for choice in action._choices_actions:
                if choice.dest == name:
                    return choice.help or ""
    return ""


def summaries(parser: argparse.ArgumentParser) -> list[tuple[str, str]]:
    """``(command path, one-line help)`` of each leaf command."""
    out = []
    for path, sub in commands(parser):
        if is_leaf(sub):
            parent = parser
            for part in path.split()[:-1]:
                parent = next(s for p, s in commands(parent) if p.split()[-1] == part)
            out.append((path, _help_of(parent, path.split()[-1])))
    return out


def reference_markdown(parser: argparse.ArgumentParser) -> str:
    """Return the CLI reference (Markdown) generated from the parser: each command's usage, options and examples."""
    lines = ["# CLI reference", "",
             "Generated from the `lmpc` parser (`python -m lmpc.cli._reference`); `lmpc COMMAND --help` prints the "
             "same text.", "", "## Global options", "", "```text", parser.format_help().rstrip(), "```", "",
             "## Exit codes", "", "| code | meaning |", "|---|---|"]
    lines += [f"| {k} | {v} |" for k, v in EXIT_CODES.items()]
    lines.append("")
    for path, sub in commands(parser):
        if not is_leaf(sub):
            continue
        lines += [f"## `lmpc {path}`", "", "```text", sub.format_help().rstrip(), "```", ""]
    return "\n".join(lines)


README_BEGIN = "<!-- cli-table: generated by `python -m lmpc.cli._reference --readme`; do not edit -->"
README_END = "<!-- end cli-table -->"


def readme_table(parser: argparse.ArgumentParser) -> str:
    """Return the README's command table, generated from the parser."""
    rows = ["| command | what it does |", "|---|---|"]
    rows += [f"| `lmpc {p}` | {h} |" for p, h in summaries(parser)]
    return "\n".join(rows)


def update_readme(parser: argparse.ArgumentParser, path: str | Path = "README.md") -> bool:
    """Rewrite the table between the markers of ``path``; returns whether the file changed."""
    p = Path(path)
    text = p.read_text()
    i, j = text.find(README_BEGIN), text.find(README_END)
    if i < 0 or j < i:
        raise SystemExit(f"{p}: the markers {README_BEGIN!r} ... {README_END!r} were not found")
    new = text[: i + len(README_BEGIN)] + "\n" + readme_table(parser) + "\n" + text[j:]
    if new != text:
        p.write_text(new)
    return new != text

