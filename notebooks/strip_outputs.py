"""Strip outputs and execution counts from notebooks before committing (no third-party tool needed).

Usage::

    python notebooks/strip_outputs.py                 # every notebooks/*.ipynb
    python notebooks/strip_outputs.py FILE.ipynb ...  # the given ones
    python notebooks/strip_outputs.py --check         # exit 1 if any notebook has outputs (CI)
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def strip(nb: dict) -> bool:
    """Remove outputs, execution counts and volatile metadata in place; True when something changed."""
    changed = False
    for cell in nb.get("cells", []):
        if cell.get("cell_type") != "code":
            continue
        if cell.get("outputs"):
            cell["outputs"] = []
            changed = True
        if cell.get("execution_count") is not None:
            cell["execution_count"] = None
            changed = True
        for key in ("execution", "collapsed", "scrolled"):
            if key in cell.get("metadata", {}):
                del cell["metadata"][key]
                changed = True
    for key in ("widgets",):
        if key in nb.get("metadata", {}):
            del nb["metadata"][key]
            changed = True
    return changed


def main(argv: list[str]) -> int:
    check = "--check" in argv
    paths = [Path(a) for a in argv if a != "--check"] or sorted(HERE.glob("*.ipynb"))
    dirty = []
    for p in paths:
        nb = json.loads(p.read_text(encoding="utf-8"))
        if strip(nb):
            dirty.append(p)
            if not check:
                p.write_text(json.dumps(nb, indent=1, ensure_ascii=False) + "\n", encoding="utf-8")
    for p in dirty:
        print(("has outputs: " if check else "stripped: ") + str(p))
    return 1 if (check and dirty) else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
