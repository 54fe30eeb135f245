"""``python -m lmpc.cli._reference [--readme]``: print the CLI reference, or rewrite the README's command table."""

import sys

from . import build_parser
from ._help import reference_markdown, update_readme

if __name__ == "__main__":  # pragma: no cover
    if "--readme" in sys.argv[1:]:
        print("README.md " + ("updated" if update_readme(build_parser()) else "already up to date"))
    else:
        print(reference_markdown(build_parser()))
