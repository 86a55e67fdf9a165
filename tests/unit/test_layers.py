"""pyproject.toml's import-linter contracts hold (the layers; the wire reached through its public
faces), and a wrong import breaks them.

``make test`` runs ``lint-imports`` before the suite; these tests check the same contracts from
pytest, and that they are not vacuous: a copy of the tree with one import from a lower layer to
a higher one, or one past ``server.wire.protocol`` to a module behind it, fails.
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
