"""The import contract (``[tool.importlinter]`` in pyproject.toml, run by ``.ci/run``): cftool's layers
import only downward. It holds on the tree, it covers every top-level module, and it fails when a
lower layer imports a higher one — planted in a copy of the package, as a function-local import too."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
pytest.importorskip("importlinter")  # the dev extra (pyproject: import-linter)


def _contract() -> dict:
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]
    (contract,) = config["contracts"]
    return contract


def _lint(root: Path) -> subprocess.CompletedProcess:
    """lint-imports on the package under ``root`` with ``root``'s pyproject.toml, in a fresh process
    (import-linter finds ``cftool`` on the path, so the copy must come first)."""
    env = {**os.environ, "PYTHONPATH": str(root)}
    code = "import sys; from importlinter.cli import lint_imports; sys.exit(lint_imports(no_cache=True))"
    return subprocess.run([sys.executable, "-c", code], cwd=root, env=env, capture_output=True, text=True, timeout=120)


def test_the_layers_contract_holds_on_the_tree_and_names_every_module():
    contract = _contract()
    assert contract["type"] == "layers" and contract["containers"] == ["cftool"]
    assert "ignore_imports" not in contract  # no upward import is let through
    named = {name.strip() for layer in contract["layers"] for name in layer.split("|")}
    package = ROOT / "cftool"
    modules = {p.stem for p in package.glob("*.py") if p.name != "__init__.py"}
    modules |= {p.name for p in package.iterdir() if (p / "__init__.py").is_file()}
    assert modules == named, f"not in a layer: {sorted(modules - named)}; gone: {sorted(named - modules)}"
    result = _lint(ROOT)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert "1 kept, 0 broken" in result.stdout


@pytest.mark.parametrize(
    "where, planted, importer, imported",
    [
        # a function-local import counts: it is how today's cycles survived
        ("envs/_planted.py", "def run():\n    from cftool import cli\n\n    return cli\n", "envs", "cli"),
        ("agents/_planted.py", "from cftool.training import Trainer\n", "agents", "training"),
        ("training/_planted.py", "def store():\n    import cftool.compare\n", "training", "compare"),
    ],
)
def test_an_upward_import_breaks_the_contract(tmp_path, where, planted, importer, imported):
    copy = tmp_path / "tree"
    shutil.copytree(ROOT / "cftool", copy / "cftool", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", copy / "pyproject.toml")
    assert _lint(copy).returncode == 0  # the copy alone is clean
    (copy / "cftool" / where).write_text(planted)
    result = _lint(copy)
    assert result.returncode == 1, result.stdout[-3000:]
    assert "BROKEN" in result.stdout
    assert f"cftool.{importer} is not allowed to import cftool.{imported}" in result.stdout
