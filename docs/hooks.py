"""mkdocs hooks: the CLI reference page is generated from the ``lmpc`` parser at build time, and the nav's
"Notebooks" section lists every executed notebook in ``docs/notebooks/`` (titles from their first heading)."""

from __future__ import annotations

import json
from pathlib import Path


def _title(path: Path) -> str:
    try:
        for cell in json.loads(path.read_text(encoding="utf-8"))["cells"]:
            if cell["cell_type"] == "markdown":
                src = "".join(cell["source"]) if isinstance(cell["source"], list) else cell["source"]
                for line in src.splitlines():
                    if line.startswith("# "):
                        return line[2:].strip()
    except (OSError, ValueError, KeyError):
        pass
    return path.stem.replace("_", " ")


def on_config(config):
    nb_dir = Path(config["docs_dir"]) / "notebooks"
    books = sorted(nb_dir.glob("[0-9][0-9]_*.ipynb"))
    if books and config["nav"] is not None:
        config["nav"].append({"Notebooks": [{_title(p): f"notebooks/{p.name}"} for p in books]})
    return config


def on_page_read_source(page, config):
    if page.file.src_uri == "cli.md":
        from lmpc.cli import build_parser
        from lmpc.cli._help import reference_markdown

        return reference_markdown(build_parser())
    return None
