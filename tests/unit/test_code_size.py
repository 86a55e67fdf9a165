"""docs/architecture.md's size rules for server/ and robot_sim/: no stateful class with more than
20 instance attributes, no function over 60 lines, no file over 500 lines.

Every module meets them (issue #17 brought 36 functions, 8 classes and 10 files down to them);
an offender fails here by name, with its size and the rule's limit.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
MAX_ATTRIBUTES, MAX_FUNCTION_LINES, MAX_FILE_LINES = 20, 60, 500

#: Base classes whose instances are data, not state: their fields are a payload's or the
#: settings', counted by the schema, not here.
DATA_BASES = {"BaseModel", "BaseSettings"}


def instance_attributes(cls: ast.ClassDef) -> set[str]:
    """Names assigned as ``self.X`` anywhere in the class (its methods, nested code included)."""
    names = set()
    for node in ast.walk(cls):
        if isinstance(node, ast.Assign):
            targets = node.targets
        elif isinstance(node, (ast.AnnAssign, ast.AugAssign)):
            targets = [node.target]
        else:
            continue
        for target in targets:
            for item in ast.walk(target):
                if isinstance(item, ast.Attribute) and isinstance(item.value, ast.Name) and item.value.id == "self":
                    names.add(item.attr)
    return names


def _is_data(cls: ast.ClassDef) -> bool:
    return any(getattr(base, "id", getattr(base, "attr", None)) in DATA_BASES for base in cls.bases)


def sizes(root: Path = ROOT) -> dict[str, tuple[int, int]]:
    """Every size over its rule: ``name -> (size, limit)``."""
    over: dict[str, tuple[int, int]] = {}
    for path in sorted([*root.glob("server/**/*.py"), *root.glob("robot_sim/**/*.py")]):
        rel, text = path.relative_to(root).as_posix(), path.read_text()
        if (lines := text.count("\n")) > MAX_FILE_LINES:
            over[rel] = (lines, MAX_FILE_LINES)
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                if (length := node.end_lineno - node.lineno + 1) > MAX_FUNCTION_LINES:
                    over[f"{rel}::{node.name}"] = (length, MAX_FUNCTION_LINES)
            elif isinstance(node, ast.ClassDef) and not _is_data(node):
                if (n := len(instance_attributes(node))) > MAX_ATTRIBUTES:
                    over[f"{rel}::{node.name}"] = (n, MAX_ATTRIBUTES)
    return over


def test_every_module_meets_the_size_rules():
    over = sizes()
    assert not over, f"over the size rules of docs/architecture.md (size, limit): {over}"


def test_the_counts_count_what_they_name():
    source = (
        "class A:\n"
        "    x = 1\n"
        "    def __init__(self):\n"
        "        self.a = self.b = 0\n"
        "        self.c: int = 1\n"
        "        self.d += 1\n"
        "        other.e = 2\n"
        "    def f(self):\n"
        "        self.a, self.g = 1, 2\n"
    )
    (cls,) = ast.parse(source).body
    assert instance_attributes(cls) == {"a", "b", "c", "d", "g"}
    model = ast.parse("class M(pydantic.BaseModel):\n    pass\n").body[0]
    assert _is_data(model) and not _is_data(cls)


def test_each_rule_catches_its_offender(tmp_path):
    package = tmp_path / "server"
    package.mkdir()
    long_function = "def f():\n" + "    x = 1\n" * 60
    many_attributes = "class C:\n    def __init__(self):\n" + "".join(f"        self.a{i} = {i}\n" for i in range(21))
    (package / "ok.py").write_text("def g():\n    return 1\n")
    (package / "long.py").write_text(long_function + many_attributes + "\n" * 430)
    assert sizes(tmp_path) == {
        "server/long.py": (long_function.count("\n") + many_attributes.count("\n") + 430, 500),
        "server/long.py::f": (61, 60),
        "server/long.py::C": (21, 20),
    }
