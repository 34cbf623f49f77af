"""The package layering (docs/architecture.md): zero import cycles, counting every import (inside
functions and under ``if TYPE_CHECKING:`` too); data loading knows nothing of simulation (the recipe
is injected). The layer contracts themselves are import-linter's (`lint-imports`, pyproject.toml)."""

from __future__ import annotations

import ast
import os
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


PACKAGES = ("equiform", "datamodules")


def package_modules() -> dict[str, Path]:
    """Dotted name -> file of every module of the two packages (a package is its ``__init__``)."""
    out = {}
    for pkg in PACKAGES:
        for path in sorted((REPO / pkg).rglob("*.py")):
            parts = list(path.relative_to(REPO).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def import_graph() -> dict[str, set[str]]:
    """Module -> the package modules it imports, every import statement counted. ``from p import x``
    is an import of ``p.x`` when that is a module, else of ``p``; a name below a module resolves to
    the module."""
    mods = package_modules()

    def resolve(name: str) -> str | None:
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = {m: set() for m in mods}
    for mod, path in mods.items():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    pkg = mod.split(".") if path.name == "__init__.py" else mod.split(".")[:-1]
                    base = ".".join(pkg[: len(pkg) - node.level + 1] + ([node.module] if node.module else []))
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in mods else base for a in node.names]
            else:
                continue
            graph[mod].update(t for t in map(resolve, targets) if t is not None and t != mod)
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                found.append(sorted(group))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_no_import_cycles_counting_every_import():
    graph = import_graph()
    assert len(graph) > 90 and sum(map(len, graph.values())) > 250  # the graph really was read
    assert cycles(graph) == []


def test_the_cycle_finder_finds_a_cycle_through_a_function_level_import():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert cycles(graph) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_no_datamodules_module_imports_the_simulator():
    offenders = {str(p.relative_to(REPO)): sorted(m for m in _imported_modules(p) if m.startswith("equiform.sim"))
                 for p in sorted((REPO / "datamodules").glob("*.py"))}
    assert {k: v for k, v in offenders.items() if v} == {}


def test_every_module_outside_the_simulator_imports_without_the_sim_extra():
    # the core install has no MuJoCo or robosuite: loading, training, serving and the evaluation
    # module itself (its load_policy checks checkpoints) import; only running a rollout needs `sim`.
    # A module of another optional extra that is not installed (serve without websockets) raises
    # MissingExtraError, which names its extra, instead of a bare ImportError
    code = (
        "import importlib, pkgutil, sys\n"
        "for name in ('mujoco', 'robosuite', 'gym_pusht', 'pymunk', 'mink'):\n"
        "    sys.modules[name] = None  # import of a blocked module raises ImportError\n"
        "import datamodules, equiform\n"
        "bad = []\n"
        "for pkg in (equiform, datamodules):\n"
        "    for info in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + '.'):\n"
        "        if info.name.startswith('equiform.sim') or info.name.endswith('__main__'):\n"
        "            continue\n"
        "        try:\n"
        "            importlib.import_module(info.name)\n"
        "        except ImportError as err:\n"
        "            if type(err).__name__ == 'MissingExtraError' and \"'sim'\" not in str(err):\n"
        "                continue  # another optional extra (serve, hub, ...), named in a one-line error\n"
        "            bad.append(f'{info.name}: {err}')\n"
        "print('\\n'.join(bad))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.strip() == ""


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


def test_a_non_editable_install_finds_the_zoo_from_the_clone_and_through_equiform_zoo(tmp_path):
    """`pip install .` (not -e): the package lives in site-packages, far from the clone's zoo/."""
    import shutil

    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy(REPO / name, src / name)
    for pkg in PACKAGES:
        shutil.copytree(REPO / pkg, src / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    site = tmp_path / "site"
    import importlib.metadata

    try:  # offline when the environment's setuptools can build a wheel itself (>= 70.1), else pip fetches one
        version = tuple(int(x) for x in importlib.metadata.version("setuptools").split(".")[:2])
    except (importlib.metadata.PackageNotFoundError, ValueError):
        version = (0, 0)
    isolation = ["--no-build-isolation"] if version >= (70, 1) else []
    r = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", *isolation, "--target", str(site), str(src)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "EQUIFORM_ZOO"}
    env["PYTHONPATH"] = str(site)

    def run(code: str, cwd: Path, **extra: str) -> subprocess.CompletedProcess:
        # -P: the working directory is not put on sys.path, so `import equiform` is the installed copy
        return subprocess.run([sys.executable, "-P", "-c", code], cwd=cwd, env={**env, **extra}, capture_output=True, text=True, timeout=300)

    where = "import equiform, equiform.zoo as zoo; assert equiform.__file__.startswith({!r}), equiform.__file__; print(zoo.resolve('zoo:lift/full'))"
    code = where.format(str(site))
    from_clone = run(code, REPO)
    assert from_clone.returncode == 0, from_clone.stderr[-2000:]
    assert Path(from_clone.stdout.strip()) == REPO / "zoo" / "lift" / "full"
    through_env = run(code, outside, EQUIFORM_ZOO=str(REPO / "zoo"))
    assert through_env.returncode == 0, through_env.stderr[-2000:]
    assert Path(through_env.stdout.strip()) == REPO / "zoo" / "lift" / "full"
    nowhere = run(code, outside)
    assert nowhere.returncode != 0
    assert "zoo:lift/full: not found" in nowhere.stderr and "set EQUIFORM_ZOO" in nowhere.stderr, nowhere.stderr[-2000:]
    cli = subprocess.run([sys.executable, "-P", "-m", "equiform.cli", "zoo", "show", "lift/full"], cwd=outside, env=env,
                         capture_output=True, text=True, timeout=300)
    assert cli.returncode != 0 and "Traceback" not in cli.stderr, cli.stderr[-2000:]
    assert len(cli.stderr.strip().splitlines()) == 1 and "EQUIFORM_ZOO" in cli.stderr


def test_a_run_written_by_the_old_layout_resumes_and_its_checkpoint_loads(tmp_path):
    """Stored class paths keep resolving: a checkpoint and run config of the layout before
    docs/architecture.md (``equiform.snapshots.EMASnapshots`` among the callbacks) resume here."""
    import shutil

    import numpy as np
    import torch
    from helpers import write_synthetic_store

    from equiform.model.policy import EquiFormPolicy

    fixture = REPO / "tests" / "fixtures" / "pre_layout_run"
    run = tmp_path / "run"
    shutil.copytree(fixture / "checkpoints", run / "checkpoints")
    write_synthetic_store(tmp_path / "data.zarr", n_episodes=4, episode_length=30, n_points=128, seed=0)
    policy = EquiFormPolicy.load_checkpoint_safely(str(run / "checkpoints" / "last.ckpt"))
    obs = {k: torch.zeros(2, *shape) for k, shape in (("point_cloud", (128, 3)), ("robot0_eef_pos", (3,)),
                                                      ("robot0_eef_quat", (4,)), ("robot0_gripper_qpos", (2,)))}
    obs["robot0_eef_quat"][..., 3] = 1.0
    obs["point_cloud"] = torch.randn(2, 128, 3, generator=torch.Generator().manual_seed(0)) * 0.1
    assert np.isfinite(np.asarray(policy.predict_action(obs))).all()
    r = subprocess.run([sys.executable, "-m", "equiform.cli", "fit", "--config", str(fixture / "config.yaml"),
                        "--data.path", "data.zarr", f"--trainer.default_root_dir={run}", "--ckpt_path", "last",
                        "--trainer.max_steps=6"],
                       cwd=tmp_path, capture_output=True, text=True, timeout=600,
                       env=dict(os.environ, PYTHONWARNINGS="ignore", OMP_NUM_THREADS="1"))
    assert r.returncode == 0, r.stderr[-3000:]
    # the run moved folders, so Lightning writes its own last checkpoint beside the copied one (last-v1.ckpt)
    steps = [torch.load(p, map_location="cpu", weights_only=True)["global_step"] for p in (run / "checkpoints").glob("*.ckpt")]
    assert max(steps) == 6 and 5 in steps  # steps 5 and 6 were trained here, after the stored step 4
    assert sorted(p.name for p in (run / "snapshots").glob("*.safetensors"))  # the old class path's callback ran
