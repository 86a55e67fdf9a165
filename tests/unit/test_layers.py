"""pyproject.toml's import-linter contracts hold (the layers; the wire reached through its public
faces), and a wrong import breaks them.

``make test`` runs ``lint-imports`` before the suite; these tests check the same contracts from
pytest, and that they are not vacuous: a copy of the tree with one import from a lower layer to
a higher one, or one past ``server.wire.protocol`` to a module behind it, fails. Within a
package the layers say nothing, so no module may be on an import cycle either (grimp, the
graph import-linter builds).
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")


def _lint(tree: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(LINT_IMPORTS), "--config", str(tree / "pyproject.toml"), "--no-cache"],
        cwd=tree,
        env={"PYTHONPATH": str(tree), "PATH": "/usr/bin:/bin"},
        capture_output=True,
        text=True,
        timeout=300,
    )


@pytest.fixture(scope="module")
def tree_copy(tmp_path_factory) -> Path:
    """The packages and the contract, copied (no venv, no node_modules)."""
    tree = tmp_path_factory.mktemp("layers")
    for package in ("server", "robot_sim"):
        shutil.copytree(ROOT / package, tree / package, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tree / "pyproject.toml")
    return tree


def test_the_tree_keeps_the_layers(tree_copy):
    result = _lint(tree_copy)
    assert result.returncode == 0, result.stdout[-3000:]


@pytest.mark.parametrize(
    ("module", "higher"),
    [
        ("server/models/robots.py", "robot_sim.sim"),  # the models below the simulator
        ("server/coaching/dmp.py", "server.service.session"),  # the engine below the service
        ("server/service/scheduler.py", "server.api.main"),  # the service below the API
    ],
)
def test_an_import_from_a_lower_layer_to_a_higher_one_fails(tree_copy, module, higher):
    path = tree_copy / module
    original = path.read_text()
    try:
        path.write_text(original + f"\nimport {higher}  # a wrong import\n")
        result = _lint(tree_copy)
    finally:
        path.write_text(original)
    assert result.returncode != 0
    assert "BROKEN" in result.stdout and higher in result.stdout


def test_an_import_past_the_wires_public_faces_fails(tree_copy):
    path = tree_copy / "server/service/scheduler.py"
    original = path.read_text()
    try:
        path.write_text(original + "\nfrom server.wire.envelope import ProtocolError  # past protocol.py\n")
        result = _lint(tree_copy)
    finally:
        path.write_text(original)
    assert result.returncode != 0
    assert "The wire through its public faces BROKEN" in result.stdout, result.stdout[-3000:]


def import_cycles(*packages: str) -> list[tuple[str, str]]:
    """Every direct import ``(importer, imported)`` whose imported module imports the importer
    back, directly or not (function-local imports count: they are imports all the same)."""
    import grimp

    graph = grimp.build_graph(*packages, cache_dir=None)
    return [
        (importer, imported)
        for importer in sorted(graph.modules)
        for imported in sorted(graph.find_modules_directly_imported_by(importer))
        if graph.chain_exists(importer=imported, imported=importer)
    ]


def test_no_module_is_on_an_import_cycle():
    assert import_cycles("server", "robot_sim") == []


def test_a_cycle_is_found(tmp_path, monkeypatch):
    package = tmp_path / "cycle_example"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "one.py").write_text("from cycle_example import two\n")
    (package / "two.py").write_text("def f():\n    from cycle_example import one  # a lazy import is one too\n")
    (package / "three.py").write_text("from cycle_example import one\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert import_cycles("cycle_example") == [
        ("cycle_example.one", "cycle_example.two"),
        ("cycle_example.two", "cycle_example.one"),
    ]
