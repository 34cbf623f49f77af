"""The package layering: data loading knows nothing of simulation (the recipe is injected)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _imported_modules(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
    return out


def test_no_datamodules_module_imports_the_simulator():
    offenders = {str(p.relative_to(REPO)): sorted(m for m in _imported_modules(p) if m.startswith("equiform.sim"))
                 for p in sorted((REPO / "datamodules").glob("*.py"))}
    assert {k: v for k, v in offenders.items() if v} == {}


def test_a_datamodule_with_a_recipe_config_is_built_without_importing_the_simulator(tmp_path):
    # the recipe is given as a plain object here; the simulator package must stay unimported
    code = (
        "import sys\n"
        "from datamodules import DatasetRecipe, EpisodeDataModule\n"
        "class Touch(DatasetRecipe):\n"
        "    def create(self, path): raise SystemExit('create called')\n"
        f"dm = EpisodeDataModule({str(tmp_path / 'x.zarr')!r}, recipe=Touch())\n"
        "assert not [m for m in sys.modules if m.startswith('equiform.sim')], [m for m in sys.modules if m.startswith('equiform.sim')]\n"
        "dm.prepare_data()\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 1 and "create called" in r.stderr, r.stderr[-2000:]


def test_a_recipe_that_creates_nothing_is_an_error(tmp_path):
    import pytest

    from datamodules import DatasetRecipe, EpisodeDataModule
    from equiform.errors import DatasetError

    class Nothing(DatasetRecipe):
        def create(self, path: Path) -> None:
            pass

    with pytest.raises(DatasetError, match="returned without creating the store"):
        EpisodeDataModule(str(tmp_path / "x.zarr"), recipe=Nothing()).prepare_data()
