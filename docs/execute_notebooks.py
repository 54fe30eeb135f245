"""Execute the notebooks of ``notebooks/`` in quick mode into ``docs/notebooks/`` (with outputs and figures)
for the docs site: ``python docs/execute_notebooks.py [--only-missing]``.

The committed notebooks stay without outputs.  In CI the test suite writes the executed notebooks there
itself (``LMPC_NOTEBOOK_OUT``, ``tests/test_notebooks.py``), so ``--only-missing`` executes only those the
tests did not produce.
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str]) -> int:
    import nbclient
    import nbformat

    out = ROOT / "docs" / "notebooks"
    out.mkdir(parents=True, exist_ok=True)
    os.environ["LMPC_NOTEBOOK_QUICK"] = "1"
    os.environ.pop("MPLBACKEND", None)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp) / "notebooks"
        shutil.copytree(ROOT / "notebooks", work, ignore=shutil.ignore_patterns("*.ipynb_checkpoints"))
        for src in sorted((ROOT / "notebooks").glob("[0-9][0-9]_*.ipynb")):
            if "--only-missing" in argv and (out / src.name).is_file():
                continue
            t0 = time.perf_counter()
            nb = nbformat.read(str(work / src.name), as_version=4)
            nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                                    resources={"metadata": {"path": str(work)}}).execute()
            nbformat.write(nb, str(out / src.name))
            print(f"{src.name}: executed in {time.perf_counter() - t0:.1f} s -> {out / src.name}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
