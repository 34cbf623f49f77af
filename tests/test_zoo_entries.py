"""The shipped zoo entries (``zoo/<task>/<variant>/``): each loads without unpickling, matches its
config, reproduces its stored reference actions, and carries the card's measurements."""

from __future__ import annotations

import pickle
from pathlib import Path

import pytest
import torch
import yaml

from equiform import zoo

REPO = Path(__file__).resolve().parents[1]
RECIPES = yaml.safe_load((REPO / "zoo" / "recipes" / "entries.yaml").read_text())
SHIPPED = [e.name for e in zoo.list_entries(REPO / "zoo")]
MAX_WEIGHTS_BYTES = 20 * 2**20  # a CPU-recipe entry's weight file (the bound)
# The same weights, observation and seed on another CPU (another BLAS kernel order) move the
# actions by float32 rounding through 10 DDIM steps; 0.1 mm / 1e-4 of a rotation-6D unit is far
# below any real change of behaviour and far above that rounding.
REFERENCE_ATOL = 1e-4


def test_every_shipped_entry_has_a_recipe():
    assert set(SHIPPED) <= set(RECIPES), f"entries without a recipe in zoo/recipes/entries.yaml: {set(SHIPPED) - set(RECIPES)}"


@pytest.mark.parametrize("name", SHIPPED)
def test_entry_loads_without_unpickling_and_reproduces_its_reference_actions(name, monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("a zoo entry must load without unpickling")

    monkeypatch.setattr(pickle, "load", refuse)
    monkeypatch.setattr(pickle, "loads", refuse)
    monkeypatch.setattr(torch, "load", refuse)
    policy = zoo.load(name, root=REPO / "zoo")
    monkeypatch.undo()  # loading is done; running it may unpickle (numba's compiled-kernel cache does)
    assert not policy.training
    entry = zoo.Entry.read(REPO / "zoo" / name, name)
    assert entry.weights.stat().st_size <= MAX_WEIGHTS_BYTES
    assert entry.metrics["weights"]["bytes"] == entry.weights.stat().st_size
    assert zoo.reference_error(entry.path) <= REFERENCE_ATOL


@pytest.mark.parametrize("name", SHIPPED)
def test_entry_card_numbers_come_from_the_recorded_evaluations(name):
    entry = zoo.Entry.read(REPO / "zoo" / name, name)
    metrics = entry.metrics
    assert set(metrics["eval"]) == set(zoo.EVAL_CONDITIONS)
    for condition, record in metrics["eval"].items():
        assert record["episodes"] >= zoo.MIN_CARD_EPISODES and record["seeds"][0] == 100000
        k = round(record["success_rate"] * record["episodes"])
        assert record["successes"] == k and record["wilson95"] == pytest.approx(zoo.wilson_interval(k, record["episodes"]), abs=1e-6)
    assert metrics["training"]["command"].startswith(f"equiform zoo train {name}")
    card = (entry.path / zoo.CARD_FILE).read_text()
    assert card == zoo.card_text(entry, f"zoo:{name}")  # the card is generated, never edited by hand


@pytest.mark.parametrize("name", SHIPPED)
def test_entry_card_equivariance_error_is_recomputed_from_its_weights(name):
    # the card's figure was measured on a frame of the training store; reference.safetensors holds
    # that frame, so the same measurement (seeded motions and sampling noise) runs here again
    from equiform.zoo.export import measure_equivariance

    entry = zoo.Entry.read(REPO / "zoo" / name, name)
    recorded = entry.metrics.get("equivariance_error")
    policy = zoo.load(name, root=REPO / "zoo")
    obs, _, _ = zoo.read_reference(entry.path)
    measured = measure_equivariance(policy, obs, n=recorded["n"] if recorded else 20)
    if recorded is None:  # a world-frame encoder: nothing to measure, on the card as here
        assert measured is None
        return
    assert measured is not None and measured["group"] == recorded["group"]
    # the same up to float rounding (which another CPU's kernels change): within a factor of 10 of
    # the card's figure, or both at rounding level
    for key, floor in (("position_m", 1e-6), ("rotation", 1e-5)):
        assert measured[key] <= max(10 * recorded[key], floor), (key, measured[key], recorded[key])
        assert recorded[key] <= max(10 * measured[key], floor), (key, measured[key], recorded[key])


def test_the_readme_zoo_table_is_the_generated_one():
    text = (REPO / "README.md").read_text()
    start, end = text.index(zoo.README_START) + len(zoo.README_START), text.index(zoo.README_END)
    assert text[start:end].strip() == zoo.readme_table(REPO / "zoo"), "run `equiform zoo readme`"
