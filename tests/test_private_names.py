"""No module of the package imports another module's private names (``from lmpc.x import _y``).

A name shared between modules is public in the module that owns it (issue 12, item 5).  Private *modules*
of a package (``lmpc.cli._help``) may be imported by their own package; only underscore names inside a
module count.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "lmpc"


def _module_name(p: Path) -> str:
    parts = p.relative_to(PKG.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {_module_name(p): p for p in PKG.rglob("*.py")}


def private_imports() -> list[str]:
    """``file:line from MODULE import _name`` for every import of a private name of another lmpc module."""
    found = []
    for name, path in sorted(MODULES.items()):
        package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
            if not isinstance(node, ast.ImportFrom):
                continue
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if not (mod == "lmpc" or mod.startswith("lmpc.")) or mod == name:
                continue
            for a in node.names:
                private = a.name.startswith("_") and not a.name.startswith("__")
                if private and f"{mod}.{a.name}" not in MODULES:       # a name, not a private submodule
                    found.append(f"{path.relative_to(PKG.parent)}:{node.lineno} from {mod} import {a.name}")
    return found


def test_no_module_imports_private_names_of_another():
    found = private_imports()
    assert not found, "imports of another module's private names:\n" + "\n".join(found)


def test_the_check_sees_a_private_import(tmp_path, monkeypatch):
    """The checker must catch what it is there to catch (a check of the check)."""
    fake = tmp_path / "lmpc"
    (fake / "sub").mkdir(parents=True)
    (fake / "__init__.py").write_text("")
    (fake / "sub" / "__init__.py").write_text("")
    (fake / "sub" / "a.py").write_text("_hidden = 1\n")
    (fake / "sub" / "b.py").write_text("def f():\n    from .a import _hidden\n    return _hidden\n")
    monkeypatch.setattr(sys.modules[__name__], "PKG", fake)
    monkeypatch.setattr(sys.modules[__name__], "MODULES", {_module_name(p): p for p in fake.rglob("*.py")})
    assert private_imports() == ["lmpc/sub/b.py:2 from lmpc.sub.a import _hidden"]
