"""`equiform experiment`: the perturbation levels, the sweeps' resume, the stability measure on a
known scene, the ablation table, and the files each writes."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

pytest.importorskip("matplotlib", reason="the experiment plots need matplotlib (extra `plots`)")

from equiform import EquiFormPolicy, zoo  # noqa: E402
from equiform.errors import UserInputError  # noqa: E402
from equiform.experiments import sweeps as ex  # noqa: E402
from equiform.testing import box_normalizer_samples  # noqa: E402


def test_sigma_in_the_papers_normalized_units():
    assert ex.sigma_normalized(0.024) == pytest.approx(0.08)
    assert ex.DEFAULT_STABILITY_SIGMAS_M[1] == pytest.approx(0.024)


def test_rigid_levels_are_a_fixed_angle_with_partial_growing_with_it_and_deterministic_for_a_seed():
    sim = pytest.importorskip("equiform.evaluation.evaluate")
    levels = [ex.RigidLevel.at(a) for a in (0, 90, 180)]
    assert [lv.partial for lv in levels] == [0.0, 0.1, 0.2] and levels[0].eval_overrides() == {}
    assert ex.RigidLevel.at(90, with_partial=False).partial == 0.0
    # the cards' rigid + partial cell is this sweep's 90-degree level
    assert levels[1].eval_overrides() == zoo.EVAL_CONDITIONS["rigid_yaw_90_partial_0.1"]
    cfg = sim.EvalConfig(task="lift", **levels[1].eval_overrides())
    a = sim._obs_transform(cfg, np.random.default_rng([0, 3]))
    b = sim._obs_transform(cfg, np.random.default_rng([0, 3]))
    c = sim._obs_transform(cfg, np.random.default_rng([0, 4]))
    yaw = np.arctan2(a.R[1, 0], a.R[0, 0])
    assert np.degrees(yaw) == pytest.approx(90.0) and np.array_equal(a.R, c.R)  # the angle is fixed, not drawn
    assert np.array_equal(a.t, b.t) and not np.array_equal(a.t, c.t) and np.abs(a.t).max() <= 0.1
    with pytest.raises(UserInputError, match="exclude each other"):
        sim.EvalConfig(task="lift", obs_yaw_deg=45.0, obs_rotate_deg=10.0).check()


def test_a_rigid_level_with_actions_mapped_back_leaves_an_equivariant_policy_unchanged():
    sim = pytest.importorskip("equiform.evaluation.evaluate")
    policy = EquiFormPolicy.from_config({"denoiser": {"class_path": "equiform.stages.FarthestPointSampler", "init_args": {"num_points": 64}},
                           "encoder": {"class_path": "equiform.stages.VNCanonicalEncoder", "init_args": {"channels": 8, "num_blocks": 1}},
                           "head": {"class_path": "equiform.stages.DDIMHead", "init_args": {
                               "noise_net": {"class_path": "equiform.stages.ConditionalUnet1D", "init_args": {"down_dims": [16, 32]}},
                               "num_inference_steps": 3}}})
    policy.fit_normalizer(box_normalizer_samples(policy, n_points=128))
    policy.eval()
    rng = np.random.default_rng(0)
    frame = {"point_cloud": (rng.uniform(-0.2, 0.2, (128, 3)) + [0, 0, 0.9]).astype(np.float32),
             "robot0_eef_pos": np.array([0.05, -0.02, 1.0], np.float32),
             "robot0_eef_quat": np.array([1.0, 0.0, 0.0, 0.0], np.float32),  # pointing down
             "robot0_gripper_qpos": np.array([0.02, -0.02], np.float32),
             "object_pos": np.zeros((1, 3)), "object_rot": np.eye(3)[None]}
    keys = ("point_cloud", "robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")
    for level in (ex.RigidLevel.at(a, with_partial=False) for a in (45, 135, 180)):
        tr = sim._obs_transform(sim.EvalConfig(task="lift", **level.eval_overrides()), np.random.default_rng([0, 1]))
        moved = tr.observation(frame)
        act = lambda f: policy.predict_action({k: np.stack([f[k], f[k]]).astype(np.float32) for k in keys},  # noqa: E731
                                              generator=torch.Generator().manual_seed(5))
        base, pred = act(frame), act(moved)
        back = np.stack([tr.action_back(a) for a in pred])
        assert np.abs(back[:, :3] - base[:, :3]).max() < 1e-4, level  # metres


def lattice_scene(frames: int = 4, step: float = 0.01) -> np.ndarray:
    g = np.arange(5) * 0.1
    pts = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    return np.stack([pts + [t * step, 0.0, 0.0] for t in range(frames)])


def test_stability_on_a_moving_lattice_gives_the_known_chamfer_distance():
    # each point's nearest neighbour in the next frame is its own copy 1 cm away (spacing 10 cm)
    result = ex.temporal_chamfer([lattice_scene()], [0.0], {"raw": lambda c: c[:, :3]})
    g = result["raw@0"]
    assert g["pairs"] == 3 and g["mean"] == pytest.approx(0.01, abs=1e-12) and g["std"] == pytest.approx(0.0, abs=1e-12)
    assert ex.chamfer(lattice_scene()[0], lattice_scene()[0]) == 0.0


def fake_evaluate(calls: list):
    def evaluate(cfg):
        calls.append((cfg.checkpoint, cfg.noise_std))
        k = int(cfg.noise_std < 0.015)
        return {"task": cfg.task, "checkpoint": cfg.checkpoint, "successes": k, "episodes": 1, "success_rate": float(k),
                "progress": {"grasped": 1.0}, "config": {a: b for a, b in asdict(cfg).items() if a not in ("task", "checkpoint")},
                "wall_s": 0.0, "results": []}
    return evaluate


def test_an_interrupted_sweep_resumes_without_rerunning_finished_cells_and_writes_the_three_files(tmp_path, monkeypatch):
    pytest.importorskip("equiform.evaluation.evaluate")
    calls: list = []
    monkeypatch.setattr(ex, "evaluate", fake_evaluate(calls))
    ex.noise_experiment("lift", ["zoo:lift/a", "zoo:lift/b"], [0.0, 0.01, 0.02], tmp_path, episodes=1)
    assert len(calls) == 6
    (tmp_path / "cells" / "zoo_lift_b__noise_0.02.json").unlink()  # as if killed before the last cell
    calls.clear()
    ex.noise_experiment("lift", ["zoo:lift/a", "zoo:lift/b"], [0.0, 0.01, 0.02], tmp_path, episodes=1)
    assert calls == [("zoo:lift/b", 0.02)]
    results = json.loads((tmp_path / "results.json").read_text())
    assert [c["success_rate"] for c in results["cells"]] == [1.0, 1.0, 0.0] * 2
    assert results["sigmas_normalized"] == pytest.approx([0.0, 0.01 / 0.3, 0.02 / 0.3], abs=1e-6)
    table = (tmp_path / "table.md").read_text()
    assert "| lift/a | 100% [" in table and "σ=0.02 m (0.07)" in table
    import matplotlib.image as mpimg

    img = mpimg.imread(tmp_path / "plot.png")
    assert img.shape[0] > 300 and img.shape[1] > 500
    # another worker count is the same cell (episodes are seeded one by one): not evaluated again
    calls.clear()
    ex.noise_experiment("lift", ["zoo:lift/a", "zoo:lift/b"], [0.0, 0.01, 0.02], tmp_path, episodes=1, workers=2)
    assert calls == []
    # another episode count is another cell: evaluated again
    calls.clear()
    ex.noise_experiment("lift", ["zoo:lift/a"], [0.0], tmp_path, episodes=2)
    assert calls == [("zoo:lift/a", 0.0)]


def test_a_cell_is_measured_again_when_the_weights_under_its_checkpoints_name_change(tmp_path, monkeypatch):
    pytest.importorskip("equiform.evaluation.evaluate")
    monkeypatch.setenv(zoo.ZOO_ENV, str(tmp_path / "zoo"))
    weights = tmp_path / "zoo" / "lift" / "a" / "model.safetensors"
    weights.parent.mkdir(parents=True)
    weights.write_bytes(b"first weights")  # only the file's bytes are read here
    calls: list = []
    monkeypatch.setattr(ex, "evaluate", fake_evaluate(calls))
    out = tmp_path / "out"
    ex.noise_experiment("lift", ["zoo:lift/a"], [0.0], out, episodes=1)
    cell_file = out / "cells" / "zoo_lift_a__noise_0.json"
    assert len(calls) == 1 and json.loads(cell_file.read_text())["weights_sha256"] == hashlib.sha256(b"first weights").hexdigest()
    calls.clear()
    ex.noise_experiment("lift", ["zoo:lift/a"], [0.0], out, episodes=1)
    assert calls == []  # the same weights: done earlier
    weights.write_bytes(b"retrained weights")  # the entry retrained under its name
    ex.noise_experiment("lift", ["zoo:lift/a"], [0.0], out, episodes=1)
    assert calls == [("zoo:lift/a", 0.0)]
    assert json.loads(cell_file.read_text())["weights_sha256"] == hashlib.sha256(b"retrained weights").hexdigest()
    # a cell written before cells recorded their weights is measured again, then kept
    old = json.loads(cell_file.read_text())
    del old["weights_sha256"]
    cell_file.write_text(json.dumps(old))
    calls.clear()
    ex.noise_experiment("lift", ["zoo:lift/a"], [0.0], out, episodes=1)
    ex.noise_experiment("lift", ["zoo:lift/a"], [0.0], out, episodes=1)
    assert calls == [("zoo:lift/a", 0.0)]


def test_the_rigid_sweep_evaluates_each_level_and_its_table_states_the_fixed_conditions(tmp_path, monkeypatch):
    pytest.importorskip("equiform.evaluation.evaluate")
    seen: list = []

    def evaluate(cfg):
        seen.append((cfg.obs_yaw_deg, cfg.obs_translate, cfg.partial))
        return fake_evaluate([])(cfg)

    monkeypatch.setattr(ex, "evaluate", evaluate)
    ex.rigid_experiment("lift", ["zoo:lift/a"], [0, 90], translate_m=0.05, out=tmp_path, episodes=1)
    assert seen == [(None, 0.1, 0.0), (90.0, 0.05, 0.1)]  # level 0 is the clean evaluation
    table = (tmp_path / "table.md").read_text()
    assert "θ > 0: translation uniform in ±0.05 m per axis, partial visibility P = 0.2·θ/180" in table
    assert "| policy | θ=0°, P=0.00 | θ=90°, P=0.10 |" in table and "| lift/a | 100% [" in table
    ex.rigid_experiment("lift", ["zoo:lift/a"], [0, 90], with_partial=False, out=tmp_path / "np", episodes=1)
    assert seen[-1] == (90.0, 0.1, 0.0) and ", no partial visibility" in (tmp_path / "np" / "table.md").read_text()


def test_a_cell_that_repeats_an_entrys_own_evaluation_is_taken_from_its_metrics(tmp_path, monkeypatch):
    sim = pytest.importorskip("equiform.evaluation.evaluate")
    from equiform import zoo

    root = tmp_path / "zoo"
    monkeypatch.setenv(zoo.ZOO_ENV, str(root))
    folder = root / "lift" / "a"
    folder.mkdir(parents=True)
    (folder / "model.safetensors").write_bytes(b"weights")  # only its presence is checked here
    card_cfg = {a: b for a, b in asdict(sim.EvalConfig(task="lift", episodes=2, workers=2, noise_std=0.01)).items()
                if a not in ("task", "checkpoint")}
    measured = {"successes": 1, "episodes": 2, "success_rate": 0.5, "progress": {"grasped": 1.0}, "config": card_cfg}
    (folder / "metrics.json").write_text(json.dumps({"task": "lift", "eval": {"noise_std_0.01": measured}}))
    calls: list = []
    monkeypatch.setattr(ex, "evaluate", fake_evaluate(calls))
    ex.noise_experiment("lift", ["zoo:lift/a"], [0.0, 0.01], tmp_path / "out", episodes=2, workers=1)
    assert calls == [("zoo:lift/a", 0.0)]  # sigma 0.01 on the same 2 seeds is the card's (1 worker or 2)
    cell = json.loads((tmp_path / "out" / "results.json").read_text())["cells"][1]
    assert (cell["successes"], cell["episodes"]) == (1, 2)
    assert cell["source"] == "zoo:lift/a metrics.json eval.noise_std_0.01 (equiform zoo train)"
    # another seed range is not the card's evaluation: evaluated
    calls.clear()
    ex.noise_experiment("lift", ["zoo:lift/a"], [0.01], tmp_path / "out3", episodes=3)
    assert calls == [("zoo:lift/a", 0.01)]


def test_camera_partial_mode_and_fresh_seeds_are_their_own_cells_and_say_so(tmp_path, monkeypatch):
    pytest.importorskip("equiform.evaluation.evaluate")
    seen: list = []

    def evaluate(cfg):
        seen.append((cfg.obs_yaw_deg, cfg.partial, cfg.drop_camera, cfg.first_seed))
        return fake_evaluate([])(cfg)

    monkeypatch.setattr(ex, "evaluate", evaluate)
    ex.rigid_experiment("lift", ["zoo:lift/a"], [0, 90], out=tmp_path, episodes=1, partial_mode="camera")
    assert seen == [(None, 0.0, None, 100_000), (90.0, 0.0, "random", 100_000)]
    table = (tmp_path / "table.md").read_text()
    assert "one camera (drawn per episode) left out of the fused cloud" in table and "seeds 100000-100000" in table
    assert json.loads((tmp_path / "results.json").read_text())["partial_mode"] == "camera"
    seen.clear()
    ex.rigid_experiment("lift", ["zoo:lift/a"], [0, 90], out=tmp_path, episodes=1, partial_mode="camera", first_seed=500)
    assert [s[3] for s in seen] == [500, 500]  # other seeds: other cells, evaluated, in their own files
    assert (tmp_path / "cells" / "zoo_lift_a__rigid_90_seeds500.json").is_file()
    assert "seeds 500-500" in (tmp_path / "table.md").read_text()
    seen.clear()
    ex.rigid_experiment("lift", ["zoo:lift/a"], [0, 90], out=tmp_path, episodes=1, partial_mode="camera")
    assert seen == []  # the default seeds' cells are still there
    with pytest.raises(UserInputError, match="--partial-mode must be one of"):
        ex.RigidLevel.at(90, partial_mode="occluded")


def test_results_recorded_before_the_seed_and_camera_options_still_match():
    sim = pytest.importorskip("equiform.evaluation.evaluate")
    wanted = {k: v for k, v in asdict(sim.EvalConfig(task="lift", episodes=50)).items() if k not in ("task", "checkpoint")}
    old = {k: v for k, v in wanted.items() if k not in ("first_seed", "drop_camera")}
    assert ex._same_result(old, wanted)
    assert not ex._same_result(old, {**wanted, "first_seed": 7})
    assert not ex._same_result(old, {**wanted, "drop_camera": "random"})


def write_entry(root: Path, name: str, seed: int, rates: dict[str, float]) -> None:
    folder = root / name
    folder.mkdir(parents=True)
    (folder / "config.yaml").write_text(yaml.safe_dump({"seed_everything": seed, "model": {}}))
    evals = {c: {"successes": int(r * 50), "episodes": 50, "success_rate": r, "wilson95": [max(r - 0.1, 0), min(r + 0.1, 1)]}
             for c, r in rates.items()}
    (folder / "metrics.json").write_text(json.dumps({"eval": evals}))


def test_ablation_table_uses_the_zoo_entries_of_the_seed_and_refuses_a_missing_seed_without_train(tmp_path, monkeypatch):
    from equiform import zoo

    root = tmp_path / "zoo"
    monkeypatch.setenv(zoo.ZOO_ENV, str(root))
    for variant, r in (("cp", 0.2), ("full", 0.6)):
        write_entry(root, f"stack_d1/{variant}", 42, {"clean": r, "noise_std_0.01": r / 2, "obs_rotate_deg_180": r})
    out = ex.ablation_experiment("stack_d1", ["cp", "full"], [42], tmp_path / "abl", episodes=50)
    table = (out / "table.md").read_text()
    assert "| full | 60% [50%, 70%] | 30% [20%, 40%] | 60% [50%, 70%] |" in table  # one seed: its interval, no std
    assert (out / "plot.png").stat().st_size > 10_000
    with pytest.raises(UserInputError, match="no stack_d1/full trained with seed 43.*--train"):
        ex.ablation_experiment("stack_d1", ["full"], [42, 43], tmp_path / "abl2")


def test_ablation_trains_a_missing_seed_under_runs_not_beside_the_results(tmp_path, monkeypatch):
    from equiform import zoo
    from equiform.experiments import sweeps

    root = tmp_path / "zoo"
    monkeypatch.setenv(zoo.ZOO_ENV, str(root))
    monkeypatch.chdir(tmp_path)
    write_entry(root, "stack_d1/full", 42, {"clean": 0.8, "noise_std_0.01": 0.6, "obs_rotate_deg_180": 0.8})
    plans = []

    def fake_train(plan):  # the entry a real `zoo train` would leave, trained with the plan's seed
        plans.append(plan)
        write_entry(plan.root, plan.entry, 43, {"clean": 0.7, "noise_std_0.01": 0.5, "obs_rotate_deg_180": 0.7})
        return plan.entry_dir

    monkeypatch.setattr(sweeps, "train_entry", fake_train)
    out = ex.ablation_experiment("stack_d1", ["full"], [42, 43], tmp_path / "docs" / "abl", train=True)
    (plan,) = plans
    assert plan.overrides == ["--seed_everything=43"]
    assert plan.run_dir == Path("outputs/ablation/stack_d1/runs/full/seed43")
    assert plan.root == Path("outputs/ablation/stack_d1/entries/seed43")
    assert sorted(p.name for p in out.iterdir()) == ["plot.png", "results.json", "table.md"]  # no weights beside the table
    assert "75.0% ± 5.0%" in (out / "table.md").read_text()  # clean: the mean ± std of 80 % and 70 %
    ex.ablation_experiment("stack_d1", ["full"], [43], tmp_path / "abl3", runs=tmp_path / "elsewhere", train=True)
    assert plans[-1].run_dir == tmp_path / "elsewhere" / "runs" / "full" / "seed43"


def test_ablation_record_writes_the_other_seeds_into_the_zoo_entry_and_its_card(tmp_path, monkeypatch):
    from equiform import zoo
    from equiform.experiments import sweeps

    root = tmp_path / "zoo"
    monkeypatch.setenv(zoo.ZOO_ENV, str(root))
    monkeypatch.chdir(tmp_path)
    write_entry(root, "stack_d1/full", 42, {"clean": 0.8, "noise_std_0.01": 0.6, "obs_rotate_deg_180": 0.8})
    shipped = json.loads((root / "stack_d1/full/metrics.json").read_text())
    (root / "stack_d1/full/metrics.json").write_text(json.dumps({**shipped, "training": {"seed": 42}}))

    def fake_train(plan, seed=43, model=None):
        write_entry(plan.root, plan.entry, seed, {"clean": 0.7, "noise_std_0.01": 0.5, "obs_rotate_deg_180": 0.6})
        return plan.entry_dir

    monkeypatch.setattr(sweeps, "train_entry", fake_train)
    ex.ablation_experiment("stack_d1", ["full"], [42, 43], tmp_path / "abl", train=True, record=True)
    metrics = json.loads((root / "stack_d1/full/metrics.json").read_text())
    (seed43,) = metrics["training_seeds"]
    assert seed43["seed"] == 43 and seed43["entry"] == "outputs/ablation/stack_d1/entries/seed43/stack_d1/full"
    assert seed43["eval"]["clean"]["success_rate"] == 0.7
    assert seed43["measured_by"] == "equiform experiment ablation --task stack_d1 --variants full --seeds 42 43 --record"
    assert metrics["eval"] == shipped["eval"]  # the shipped weights' own evaluations are kept
    card = (root / "stack_d1/full/README.md").read_text()
    assert "### Training seeds" in card and "| mean ± std | | 75.0% ± 5.0% |" in card
    # a seed trained with another recipe is refused, naming its config and the difference; nothing is written
    other = tmp_path / "outputs/ablation/stack_d1/entries/seed43/stack_d1/full/config.yaml"
    other.write_text(yaml.safe_dump({"seed_everything": 43, "model": {}, "trainer": {"max_steps": 99}}))
    with pytest.raises(UserInputError, match=r"seed43/stack_d1/full/config.yaml is not stack_d1/full's recipe .*trainer.max_steps 99"):
        ex.ablation_experiment("stack_d1", ["full"], [42, 43], tmp_path / "abl", record=True)
    with pytest.raises(UserInputError, match=r"stack_d1/full's own training seed \(42\) is not among --seeds \[43\]"):
        ex.ablation_experiment("stack_d1", ["full"], [43], tmp_path / "abl", record=True)


def test_ablation_record_refusing_one_variant_writes_no_entry(tmp_path, monkeypatch):
    from equiform import zoo
    from equiform.experiments import sweeps

    root = tmp_path / "zoo"
    monkeypatch.setenv(zoo.ZOO_ENV, str(root))
    seeds = tmp_path / "seed43"
    for variant in ("full", "cp"):
        write_entry(root, f"stack_d1/{variant}", 42, {"clean": 0.8})
        write_entry(seeds, f"stack_d1/{variant}", 43, {"clean": 0.7})
    (seeds / "stack_d1/cp/config.yaml").write_text(yaml.safe_dump({"seed_everything": 43, "model": {"head": "flow"}}))
    before = {v: (root / f"stack_d1/{v}/metrics.json").read_text() for v in ("full", "cp")}
    trained = {v: [zoo.Entry.read(root / f"stack_d1/{v}", f"stack_d1/{v}"), zoo.Entry.read(seeds / f"stack_d1/{v}", f"stack_d1/{v}")]
               for v in ("full", "cp")}  # full's seed is fine, cp's was trained with another model
    with pytest.raises(UserInputError, match=r"seed43/stack_d1/cp/config.yaml is not stack_d1/cp's recipe .*model section differs"):
        sweeps.record_seeds("stack_d1", trained, "equiform experiment ablation --record")
    assert {v: (root / f"stack_d1/{v}/metrics.json").read_text() for v in ("full", "cp")} == before
    assert not (root / "stack_d1/full/README.md").exists()
    # both fine: both written
    (seeds / "stack_d1/cp/config.yaml").write_text(yaml.safe_dump({"seed_everything": 43, "model": {}}))
    trained["cp"][1] = zoo.Entry.read(seeds / "stack_d1/cp", "stack_d1/cp")
    assert sweeps.record_seeds("stack_d1", trained, "cmd") == [root / "stack_d1/full", root / "stack_d1/cp"]
