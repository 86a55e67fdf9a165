"""docs/architecture.md's module map is true to the code: every module it lists exists, and
every module of ``server/`` and ``robot_sim/`` is listed (as test_operations.py does for the
operations table)."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
DOC = ROOT / "docs" / "architecture.md"
_FOLDER = re.compile(r"^((?:server|robot_sim)(?:/[a-z_0-9]+)*/)\s")
_MODULE = re.compile(r"^\s+([a-z_0-9]+\.py)\s")
_TOP_MODULE = re.compile(r"^(server/[a-z_0-9]+\.py)\s")


def _listed_modules() -> set[str]:
    """Paths of the modules in the doc's first code block (a folder line, then its modules indented)."""
    block = DOC.read_text().split("```")[1]
    listed, folder = set(), None
    for line in block.splitlines():
        if m := _FOLDER.match(line):
            folder = m.group(1)
        elif m := _TOP_MODULE.match(line):
            listed.add(m.group(1))
        elif (m := _MODULE.match(line)) and folder is not None:
            listed.add(folder + m.group(1))
    return listed


def _code_modules() -> set[str]:
    return {
        str(p.relative_to(ROOT))
        for package in ("server", "robot_sim")
        for p in (ROOT / package).rglob("*.py")
        if p.name != "__init__.py" and "__pycache__" not in p.parts
    }


def test_every_listed_module_exists():
    assert sorted(_listed_modules() - _code_modules()) == []


def test_every_module_is_listed():
    assert sorted(_code_modules() - _listed_modules()) == []
