"""The first commands a user types answer without importing torch or Lightning.

`equiform --help`, `data --help`, `data info`, `zoo list` and the other commands' `--help` run in a
fresh interpreter; the test reads which heavy packages that interpreter imported (a behaviour
test: what is imported, not how long it takes).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import write_synthetic_store

REPO = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "lightning", "pytorch_lightning", "jsonargparse", "mujoco", "robosuite")

# runs `equiform ARGS...` in process, then prints the heavy packages it imported as JSON on stderr
PROBE = """
import json, sys
from equiform.cli import main
code = 0
try:
    main(sys.argv[1:])
except SystemExit as exit:
    code = exit.code or 0
heavy = sorted({name.split(".")[0] for name in sys.modules} & set(%r))
print("PROBE " + json.dumps({"code": code, "heavy": heavy}), file=sys.stderr)
""" % (HEAVY,)


def environment() -> dict[str, str]:
    """This checkout first on the path (the subprocess imports the code under test)."""
    path = os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH", "")) if p)
    return dict(os.environ, PYTHONPATH=path, PYTHONWARNINGS="ignore")


def probe(*args: str, cwd: Path) -> dict:
    env = environment()
    r = subprocess.run([sys.executable, "-c", PROBE, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=120)
    line = next((x for x in r.stderr.splitlines() if x.startswith("PROBE ")), None)
    assert line is not None, r.stderr[-3000:]
    return {**json.loads(line.removeprefix("PROBE ")), "stdout": r.stdout}


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("startup") / "data.zarr"
    write_synthetic_store(path, n_episodes=2, episode_length=10, n_points=32)
    return path


@pytest.mark.parametrize("args", [
    ["--help"],
    ["data", "--help"],
    ["data", "info", "--help"],
    ["zoo", "list"],
    ["zoo", "--help"],
    ["eval", "--help"],
    ["experiment", "--help"],
])
def test_help_and_zoo_list_import_neither_torch_nor_lightning(args, tmp_path):
    r = probe(*args, cwd=tmp_path)
    assert r["code"] == 0
    assert r["heavy"] == [], f"equiform {' '.join(args)} imported {r['heavy']}"
    assert r["stdout"].strip()


def test_zoo_list_shows_the_entries_without_torch(tmp_path):
    r = probe("zoo", "list", cwd=tmp_path)
    assert "lift/full" in r["stdout"] and r["heavy"] == []


def test_data_info_reads_a_store_with_zarr_and_numpy_only(store, tmp_path):
    r = probe("data", "info", str(store), cwd=tmp_path)
    assert r["code"] == 0
    assert r["heavy"] == []
    assert "point_cloud" in r["stdout"] and "robot0_eef_pos" in r["stdout"]


def test_a_trainer_command_still_gets_lightning(tmp_path):
    r = probe("fit", "--help", cwd=tmp_path)
    assert r["code"] == 0
    assert "lightning" in r["heavy"] and "torch" in r["heavy"]
    assert "--config" in r["stdout"]


def test_the_packages_expose_their_names_lazily(tmp_path):
    code = (
        "import sys, equiform, datamodules, equiform.geometry as g, equiform.model.schema\n"
        "before = 'torch' in sys.modules\n"
        "from equiform import EquiFormPolicy, Schema, get_schema\n"
        "from datamodules import EpisodeDataModule, ZarrEpisodeStore\n"
        "import lightning\n"
        "assert issubclass(EquiFormPolicy, lightning.LightningModule) and issubclass(EpisodeDataModule, lightning.LightningDataModule)\n"
        "assert get_schema('mimicgen').action_dim == 10 and isinstance(get_schema('mimicgen'), Schema)\n"
        "assert g.rotation_dim('rot6d_rows') == 6 and callable(g.knn) and ZarrEpisodeStore.__module__ == 'datamodules.store'\n"
        "assert {'EquiFormPolicy', 'Schema'} <= set(dir(equiform))\n"
        "try:\n"
        "    equiform.no_such_name\n"
        "except AttributeError as err:\n"
        "    assert 'no_such_name' in str(err)\n"
        "else:\n"
        "    raise AssertionError('no AttributeError')\n"
        "print(before)\n"
    )
    env = environment()
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.strip() == "False"  # importing the packages (and the schema) did not import torch
