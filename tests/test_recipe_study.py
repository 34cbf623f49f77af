"""`equiform experiment recipe`: the study file's checks, one evaluation per kept checkpoint,
CPU hours from the run's logs, the plateau test, and resumable training of the settings."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

pytest.importorskip("matplotlib", reason="the experiment plots need matplotlib (extra `plots`)")

from equiform.errors import UserInputError  # noqa: E402
from equiform.experiments import recipe, zoo_train  # noqa: E402


def write_study(path: Path, settings: dict, episodes: int = 20) -> Path:
    path.write_text(json.dumps({"entry": "stack_d1/full", "curve_episodes": episodes, "settings": settings}))  # JSON is YAML
    return path


def fake_run(run_dir: Path, steps: list[int], s_per_step: float) -> None:
    """Kept checkpoints at ``steps`` and a TensorBoard log whose train/loss points are ``s_per_step`` apart per step."""
    from torch.utils.tensorboard import SummaryWriter

    if (run_dir / "checkpoints").is_dir():
        return
    (run_dir / "checkpoints").mkdir(parents=True)
    for i, step in enumerate(steps):
        (run_dir / "checkpoints" / f"epoch{i}-step{step}.ckpt").write_bytes(b"")
    (run_dir / "checkpoints" / "last.ckpt").write_bytes(b"")  # not a kept checkpoint: no step in its name
    writer = SummaryWriter(str(run_dir / "lightning_logs" / "version_0"))
    for step in range(0, steps[-1] + 1, 50):
        writer.add_scalar("train/loss", 1.0, step, walltime=1000.0 + step * s_per_step)
    writer.close()


def fake_evaluate(calls: list, rates: dict):
    def evaluate(cfg):
        calls.append(cfg.checkpoint)
        step = int(Path(cfg.checkpoint).stem.split("step")[-1])
        k = rates[(Path(cfg.checkpoint).parents[1].name, step)]
        return {"task": cfg.task, "checkpoint": cfg.checkpoint, "successes": k, "episodes": cfg.episodes,
                "success_rate": k / cfg.episodes, "progress": {"grasped": k / cfg.episodes}, "config": {}, "wall_s": 0.0,
                "results": [{"seed": 100000 + i, "success": i < k} for i in range(cfg.episodes)]}
    return evaluate


@pytest.mark.parametrize("body, key", [
    ({"settings": {"a": []}}, "entry"),
    ({"entry": "stack_d1/full"}, "settings"),
    ({"entry": "stack_d1/full", "settings": {"a": "--model.lr=1"}}, "settings.a"),
    ({"entry": "stack_d1/full", "settings": {"a": ["model.lr=1"]}}, "settings.a"),
    ({"entry": "stack_d1/full", "settings": {"a/b": []}}, "a/b"),
    ({"entry": "stack_d1/full", "settings": {"a": []}, "curve_episodes": 0}, "curve_episodes"),
    ({"entry": "stack_d1/nope", "settings": {"a": []}}, "stack_d1/nope"),
])
def test_a_malformed_study_file_is_one_line_naming_its_key(tmp_path, body, key):
    path = tmp_path / "study.yaml"
    path.write_text(json.dumps(body))
    with pytest.raises(UserInputError, match=key.replace("/", ".")) as err:
        recipe.read_study(path)
    assert "\n" not in str(err.value)
    with pytest.raises(UserInputError, match="no study file"):
        recipe.read_study(tmp_path / "missing.yaml")


def test_the_study_evaluates_each_kept_checkpoint_once_with_cpu_hours_and_the_plateau_test(tmp_path, monkeypatch):
    study = write_study(tmp_path / "study.yaml", {"slow": ["--model.lr=8e-5"], "fast": ["--model.lr=3e-4"]}, episodes=20)
    out = tmp_path / "out"
    fake_run(out / "runs" / "slow", [1000, 2000, 3000, 4000], s_per_step=0.5)
    fake_run(out / "runs" / "fast", [1000, 2000], s_per_step=0.9)
    rates = {("slow", 1000): 2, ("slow", 2000): 10, ("slow", 3000): 11, ("slow", 4000): 11, ("fast", 1000): 5, ("fast", 2000): 15}
    calls: list = []
    monkeypatch.setattr(zoo_train, "evaluate", fake_evaluate(calls, rates))
    recipe.recipe_experiment(study, out, runs=out / "runs")
    assert len(calls) == 6
    results = json.loads((out / "results.json").read_text())
    slow, fast = results["settings"]
    assert slow["setting"] == "slow" and slow["s_per_step"] == pytest.approx(0.5)
    assert [p["step"] for p in slow["points"]] == [1000, 2000, 3000, 4000]
    assert slow["points"][1]["cpu_hours"] == pytest.approx(2000 * 0.5 / 3600, abs=1e-3)
    # last three points 50, 55, 55 %: +2.5 points per 1,000 steps, under the zoo's 3
    assert slow["slope_last3"] == pytest.approx(2.5) and slow["plateau"] is True
    assert slow["best"]["step"] == 3000  # the earliest of the best
    assert fast["slope_last3"] is None and fast["plateau"] is False  # two points: no plateau test
    table = (out / "table.md").read_text()
    assert "| slow | --model.lr=8e-5 | 0.50 | 4 | 11/20 (3,000, 0.4 h) | 11/20 at 4,000 | +2.5 (plateau) |" in table
    assert "| fast | --model.lr=3e-4 | 0.90 | 2 | 15/20 (2,000, 0.5 h) | 15/20 at 2,000 | n/a |" in table
    assert (out / "plot.png").stat().st_size > 10_000
    # a rerun evaluates only what is new; --settings restricts the study
    calls.clear()
    (out / "runs" / "fast" / "checkpoints" / "epoch2-step3000.ckpt").write_bytes(b"")
    rates[("fast", 3000)] = 16
    recipe.recipe_experiment(study, tmp_path / "docs", only=["fast"], runs=out / "runs")
    assert (tmp_path / "docs" / "table.md").is_file() and not (tmp_path / "docs" / "runs").exists()
    assert [Path(c).name for c in calls] == ["epoch2-step3000.ckpt"]
    assert [s["setting"] for s in json.loads((tmp_path / "docs" / "results.json").read_text())["settings"]] == ["fast"]
    with pytest.raises(UserInputError, match="--settings nope"):
        recipe.recipe_experiment(study, out, only=["nope"], runs=out / "runs")


def test_a_setting_without_checkpoints_asks_for_train_and_training_resumes_until_its_arguments_are_done(tmp_path, monkeypatch):
    study = write_study(tmp_path / "study.yaml", {"a": ["--trainer.max_steps=2000"]})
    out = tmp_path / "out"
    monkeypatch.chdir(tmp_path)  # the default folders: outputs/recipe/stack_d1_full/runs/<setting>
    out = Path("outputs") / "recipe" / "stack_d1_full"
    with pytest.raises(UserInputError, match="pass --train"):
        recipe.recipe_experiment(study)
    fits: list = []
    status = {"code": 143}

    def fake_fit(args):
        fits.append(args)
        if status["code"] == 0:
            fake_run(out / "runs" / "a", [1000, 2000], s_per_step=0.5)
        return subprocess.CompletedProcess(args, status["code"])

    monkeypatch.setattr(recipe, "equiform_subprocess", fake_fit)
    monkeypatch.setattr(zoo_train, "evaluate", fake_evaluate([], {("a", 1000): 1, ("a", 2000): 3}))
    with pytest.raises(SystemExit) as stopped:  # preempted: the status passes through, nothing recorded as done
        recipe.recipe_experiment(study, train=True)
    assert stopped.value.code == 143 and not (out / "runs" / "a" / "fit_done.json").exists()
    status["code"] = 0
    assert recipe.recipe_experiment(study, train=True) == out and (out / "table.md").is_file()
    args = fits[-1]
    assert args[0] == "fit" and "--ckpt_path=auto" in args and "--trainer.max_steps=2000" in args
    assert f"--trainer.default_root_dir={out / 'runs' / 'a'}" in args
    configs = [args[i + 1] for i, a in enumerate(args) if a == "--config"]
    assert configs == zoo_train.recipe_configs("stack_d1/full")  # the entry's recipe first
    recipe.recipe_experiment(study, train=True)
    assert len(fits) == 2  # done with these arguments: not started again
    write_study(tmp_path / "study.yaml", {"a": ["--trainer.max_steps=3000"]})
    recipe.recipe_experiment(study, train=True)
    assert len(fits) == 3 and "--trainer.max_steps=3000" in fits[-1]  # new arguments: resumed
