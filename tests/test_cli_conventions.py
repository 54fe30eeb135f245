"""One CLI convention for every command: help with defaults and examples, one spelling per concept,
--json prints only JSON, -v/--quiet, documented exit codes, a closed pipe ends quietly, README table generated."""

import argparse
import io
import json
import sys
from pathlib import Path

import pytest

from lmpc.cli import build_parser, main
from lmpc.cli._help import EXAMPLES, EXIT_CODES, commands, is_leaf, readme_table, reference_markdown

PARSER = build_parser()
LEAVES = [(p, s) for p, s in commands(PARSER) if is_leaf(s)]
#: spellings replaced by one name per concept (cycle, excerpt, progress)
RETIRED = {"--t-end", "--trace", "--start", "--window", "--whtc-window", "--ftp"}


def _options(sub):
    return [a for a in sub._actions if a.option_strings and not isinstance(a, argparse._HelpAction)]


@pytest.mark.parametrize("path, sub", LEAVES, ids=[p for p, _ in LEAVES])
def test_every_option_has_help_and_the_command_has_examples(path, sub):
    missing = [a.option_strings[0] for a in _options(sub) if not a.help]
    assert not missing, f"lmpc {path}: options without help: {missing}"
    assert path in EXAMPLES or path.split()[0] == "bench", f"lmpc {path}: no examples in lmpc.cli._help.EXAMPLES"
    assert "examples:" in sub.format_help()


@pytest.mark.parametrize("path, sub", LEAVES, ids=[p for p, _ in LEAVES])
def test_one_spelling_per_concept(path, sub):
    opts = {o for a in _options(sub) for o in a.option_strings}
    assert not opts & RETIRED, f"lmpc {path}: retired spellings {sorted(opts & RETIRED)}"


def test_defaults_are_shown_in_help():
    text = dict(LEAVES)["realtime"].format_help()
    assert "(default: 1.0)" in text and "(default: whtc)" in text
    assert "(default: None)" not in reference_markdown(PARSER)


def test_exit_codes_are_documented_in_help():
    text = PARSER.format_help()
    for code in EXIT_CODES:
        assert f"  {code} " in text


def test_json_prints_only_json(capsys):
    assert main(["cycle", "show", "case-study", "--json"]) == 0
    out = capsys.readouterr().out
    assert json.loads(out)["name"] == "case-study"


def test_case_show_json_carries_case_and_assumptions(capsys):
    assert main(["case", "show", "C", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["case"]["supervisor"]["scenario"] == "C" and all(a.startswith("ASSUMED") for a in d["assumptions"])


def test_case_schema_is_json(capsys):
    assert main(["case", "schema"]) == 0
    assert json.loads(capsys.readouterr().out)["title"] == "lmpc case file"


def test_bad_case_file_is_a_one_line_error(tmp_path, capsys):
    p = tmp_path / "bad.toml"
    p.write_text("[cycle]\ndurration = 5\n")
    assert main(["case", "show", str(p)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "did you mean 'cycle.duration'" in err and str(p) in err


class _ClosedPipe(io.TextIOBase):
    def write(self, s):
        raise BrokenPipeError(32, "Broken pipe")

    def fileno(self):
        raise io.UnsupportedOperation("no descriptor")


def test_closed_pipe_ends_quietly(monkeypatch, capsys):
    monkeypatch.setattr(sys, "stdout", _ClosedPipe())
    assert main(["cycle", "show", "whtc"]) == 141
    assert "Traceback" not in capsys.readouterr().err


def test_closed_pipe_in_a_real_pipe():
    import subprocess

    code = "import sys; from lmpc.cli import main; sys.exit(main(['case', 'schema']))"
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stdout.read(10)
    p.stdout.close()               # the reader goes away, as `| head -c 10`
    err = p.stderr.read().decode()
    assert p.wait() in (0, 141) and "Traceback" not in err and "BrokenPipeError" not in err


def test_quiet_and_verbose_set_the_library_log_level():
    import logging

    from lmpc.cli import setup_logging

    setup_logging(0, True)
    assert logging.getLogger("lmpc").level == logging.ERROR
    setup_logging(1, False)
    assert logging.getLogger("lmpc").level == logging.DEBUG
    setup_logging(0, False)
    assert logging.getLogger("lmpc").level == logging.INFO
    args = PARSER.parse_args(["run", "--quiet"])          # accepted after the command too
    assert args.quiet is True
    assert PARSER.parse_args(["--quiet", "run"]).quiet is True


def test_readme_table_is_generated_from_the_parser():
    from lmpc.cli._help import README_BEGIN, README_END

    text = (Path(__file__).resolve().parent.parent / "README.md").read_text()
    table = text[text.index(README_BEGIN) + len(README_BEGIN):text.index(README_END)].strip()
    assert table == readme_table(PARSER), "run: python -m lmpc.cli._reference --readme"
