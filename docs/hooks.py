"""mkdocs hooks: the CLI reference page is generated from the ``lmpc`` parser at build time."""

from __future__ import annotations


def on_page_read_source(page, config):
    if page.file.src_uri == "cli.md":
        from lmpc.cli import build_parser
        from lmpc.cli._help import reference_markdown

        return reference_markdown(build_parser())
    return None
