"""Media files: H.264 mp4 videos, TensorBoard images and GIFs, the rasterizer and `equiform data view`.

Each file is read back with an independent reader: mp4 with imageio-ffmpeg's ffmpeg reader, event
files with tensorboard's EventAccumulator, PNG and GIF with Pillow.
"""

from __future__ import annotations

import io
import subprocess
import sys
from pathlib import Path

import imageio_ffmpeg
import lightning as L
import numpy as np
import pytest
import torch
from lightning.pytorch.loggers import TensorBoardLogger
from PIL import Image
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from datamodules import EpisodeDataModule
from equiform import EquiFormPolicy
from equiform.cli.commands import run_data_command
from equiform.errors import UserInputError
from equiform.render import raster
from equiform.render.video import add_gif_summary, encode_gif, write_video
from equiform.stages import FarthestPointSampler
from equiform.training.validation_pictures import ValidationPictures, validation_window
from tests.helpers import write_synthetic_store
from tests.policy_helpers import box_samples, small_model_config

SMALL_VN = {"class_path": "equiform.stages.VNCanonicalEncoder", "init_args": {"channels": 16, "frame_hidden": [32, 16]}}


def read_mp4(path: Path) -> tuple[dict, np.ndarray]:
    """ffmpeg's view of an mp4: its metadata (codec, pix_fmt, size) and every decoded frame ``(T, H, W, 3)``."""
    reader = imageio_ffmpeg.read_frames(str(path))
    meta = next(reader)
    w, h = meta["size"]
    frames = [np.frombuffer(f, dtype=np.uint8).reshape(h, w, 3) for f in reader]
    return meta, np.stack(frames)


def event_images(log_dir: Path) -> EventAccumulator:
    acc = EventAccumulator(str(log_dir), size_guidance={"images": 0})
    acc.Reload()
    return acc


def colored_frames(n: int, h: int, w: int) -> list[np.ndarray]:
    """Distinct frames: red ramp over time, green fixed, blue left-right ramp (channel order is checked)."""
    frames = []
    for i in range(n):
        f = np.zeros((h, w, 3), dtype=np.uint8)
        f[..., 0] = 40 + 30 * i
        f[..., 1] = 120
        f[..., 2] = np.linspace(0, 250, w).astype(np.uint8)[None, :]
        frames.append(f)
    return frames


# ---------------------------------------------------------------------------------------- mp4
def test_write_video_is_h264_yuv420p_with_every_frame_and_an_even_size(tmp_path):
    frames = colored_frames(7, 21, 33)  # odd sizes: yuv420p needs even ones
    path = write_video(frames, tmp_path / "sub" / "v.mp4", fps=20)
    meta, decoded = read_mp4(path)
    assert meta["codec"].startswith("h264") and meta["pix_fmt"].startswith("yuv420p")
    assert meta["size"] == (34, 22) and meta["fps"] == 20.0
    assert decoded.shape == (7, 22, 34, 3)
    # colours survive (RGB order, not BGR): lossy, so within a few levels on the frames' flat parts
    for i in (0, 6):
        assert abs(float(decoded[i, 4:18, 4:30, 0].mean()) - (40 + 30 * i)) < 6
        assert abs(float(decoded[i, 4:18, 4:30, 1].mean()) - 120) < 6
    assert decoded[3, 10, 2, 2] < 60 and decoded[3, 10, 30, 2] > 190  # blue grows left to right
    assert not list(tmp_path.glob("sub/*.partial"))


def test_write_video_refuses_bad_frames_and_leaves_no_file(tmp_path):
    out = tmp_path / "v.mp4"
    with pytest.raises(ValueError, match="no frames"):
        write_video([], out)
    with pytest.raises(ValueError, match=r"frame 1 is \(8, 10, 3\), frame 0 is \(8, 8, 3\)"):
        write_video([np.zeros((8, 8, 3), np.uint8), np.zeros((8, 10, 3), np.uint8)], out)
    with pytest.raises(ValueError, match=r"frame 0 must be a non-empty \(H, W, 3\) uint8 RGB image, got \(8, 8, 3\) float64"):
        write_video([np.zeros((8, 8, 3))], out)
    with pytest.raises(ValueError, match="fps must be > 0"):
        write_video(colored_frames(2, 8, 8), out, fps=0)
    assert list(tmp_path.iterdir()) == []


def test_video_flag_without_imageio_ffmpeg_is_refused_before_any_rollout(monkeypatch):
    import importlib.util

    from equiform.render.video import check_video_writer

    check_video_writer("--video 'v.mp4'")  # installed: no error
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "imageio_ffmpeg" else real(name, *a))
    with pytest.raises(UserInputError, match=r"--video 'v.mp4': writing an mp4 needs imageio-ffmpeg .*pip install imageio-ffmpeg"):
        check_video_writer("--video 'v.mp4'")


def test_eval_video_is_a_browser_playable_mp4_of_the_first_episode(tmp_path):
    pytest.importorskip("equiform.sim.tasks", reason="needs the sim extra: pip install -e '.[sim]'")
    out = tmp_path / "rollout.mp4"
    r = subprocess.run([sys.executable, "-m", "equiform.cli", "eval", "--checkpoint", "expert", "--task", "lift",
                        "--episodes", "1", "--max-steps", "6", "--video", str(out)],
                       capture_output=True, text=True, cwd=tmp_path, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    meta, decoded = read_mp4(out)
    assert meta["codec"].startswith("h264") and meta["pix_fmt"].startswith("yuv420p")
    assert decoded.shape == (6, 256, 256, 3)  # one frame per control step, the env's 256 px camera
    assert decoded.std() > 10  # a rendered scene, not a blank frame


# ---------------------------------------------------------------------------------------- TensorBoard GIF
def test_gif_summary_holds_every_frame_at_its_size(tmp_path):
    frames = colored_frames(5, 24, 40)
    writer = TensorBoardLogger(str(tmp_path), name="tb", version=0).experiment
    add_gif_summary(writer, "rollout", frames, step=7, fps=10)
    writer.flush()
    (event,) = event_images(tmp_path / "tb" / "version_0").Images("rollout")
    assert (event.step, event.width, event.height) == (7, 40, 24)
    gif = Image.open(io.BytesIO(event.encoded_image_string))
    assert gif.format == "GIF" and gif.size == (40, 24) and gif.n_frames == 5
    assert gif.info["duration"] == 100  # 10 fps
    gif.seek(4)
    assert abs(int(np.asarray(gif.convert("RGB"))[12, 20, 0]) - (40 + 30 * 4)) < 12
    assert encode_gif(frames)[:6] == b"GIF89a"


def test_sim_eval_callback_writes_the_rollout_as_mp4_and_tensorboard_gif(tmp_path):
    pytest.importorskip("equiform.sim.tasks", reason="needs the sim extra: pip install -e '.[sim]'")
    from equiform.evaluation.callback import SimEvalCallback

    policy = EquiFormPolicy.from_config(small_model_config())
    policy.fit_normalizer(box_samples(policy, centre=(0.0, 0.0, 1.0), size=0.5, seed=0))
    trainer = L.Trainer(logger=TensorBoardLogger(str(tmp_path), name="tb", version=0), default_root_dir=str(tmp_path),
                        enable_progress_bar=False, accelerator="cpu")
    cb = SimEvalCallback("lift", max_steps=6, video=True)
    path = cb.log_rollout(trainer, cb.record_rollout(policy))
    trainer.logger.experiment.flush()
    assert path == tmp_path / "tb" / "version_0" / "videos" / "sim-lift-step0.mp4"
    meta, decoded = read_mp4(path)
    assert meta["codec"].startswith("h264") and decoded.shape == (6, 256, 256, 3)
    (event,) = event_images(tmp_path / "tb" / "version_0").Images("sim/lift/rollout")
    assert (event.width, event.height) == (128, 128)  # half size
    gif = Image.open(io.BytesIO(event.encoded_image_string))
    assert gif.format == "GIF" and gif.size == (128, 128) and 1 <= gif.n_frames <= 3  # every 2nd of 6 frames


# ---------------------------------------------------------------------------------------- rasterizer
def test_views_are_not_mirrored_and_nearer_points_cover_farther_ones():
    bounds = raster.Bounds(np.zeros(3), 1.0)
    xy = raster.Panel("xy", bounds, size=100)
    (r0, r1), (c0, c1) = xy.pixels(np.array([[0.0, 0.0, 0.0], [0.5, 0.5, 0.0]]))
    assert c1 > c0 and r1 < r0  # +x right, +y up seen from above
    yz = raster.Panel("yz", bounds, size=100)
    (r0, r1), (c0, c1) = yz.pixels(np.array([[0.0, 0.0, 0.0], [0.0, 0.5, 0.5]]))
    assert c1 > c0 and r1 < r0  # seen from +x: +y right, +z up
    xz = raster.Panel("xz", bounds, size=100)
    # two points on one pixel of the xz view: the one at smaller y is nearer the viewer at -y and wins
    xz.points(np.array([[0.1, -0.5, 0.1], [0.1, 0.5, 0.1]]), np.array([[255, 0, 0], [0, 0, 255]]), radius=0, shade=False)
    (r,), (c,) = xz.pixels(np.array([[0.1, 0.0, 0.1]]))
    assert tuple(xz.image[r, c]) == (255, 0, 0)
    assert (xz.image != 255).any(axis=2).sum() == 1


def test_png_round_trips_exactly(tmp_path):
    img = np.random.default_rng(0).integers(0, 256, size=(13, 17, 3), dtype=np.uint8)
    path = raster.write_png(img, tmp_path / "x.png")
    back = Image.open(path)
    assert back.size == (17, 13) and back.mode == "RGB"
    assert np.array_equal(np.asarray(back), img)
    with pytest.raises(ValueError, match=r"expected a non-empty \(H, W, 3\) uint8 image"):
        raster.encode_png(img.astype(np.float32))


# ---------------------------------------------------------------------------------------- validation pictures
@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    return write_synthetic_store(tmp_path_factory.mktemp("store") / "s.zarr", n_episodes=3, episode_length=16, n_points=64)


def _policy(**overrides):
    policy = EquiFormPolicy.from_config(small_model_config(num_points=32, **overrides))
    policy.fit_normalizer(box_samples(policy, centre=(0.0, 0.0, 0.9), size=0.5, seed=0))
    return policy.eval()


def _non_white(image: np.ndarray) -> int:
    return int((image != 255).any(axis=-1).sum())


def test_validation_pictures_are_logged_to_tensorboard_at_each_validation(store, tmp_path):
    torch.manual_seed(0)
    policy = EquiFormPolicy.from_config(small_model_config(num_points=32, encoder=SMALL_VN))
    dm = EpisodeDataModule(str(store), batch_size=8, val_ratio=0.34, seed=0, num_workers=0)
    trainer = L.Trainer(accelerator="cpu", max_steps=2, val_check_interval=1, limit_val_batches=1, num_sanity_val_steps=1,
                        logger=TensorBoardLogger(str(tmp_path), name="tb", version=0), enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False,
                        callbacks=[ValidationPictures(sample_index=1, panel_size=48)])
    trainer.fit(policy, datamodule=dm)
    trainer.logger.experiment.flush()
    acc = event_images(tmp_path / "tb" / "version_0")
    names = ("cloud_raw", "cloud_denoised", "cloud_canonical", "action_chunk")
    assert sorted(acc.Tags()["images"]) == sorted(f"pictures/{n}" for n in names)
    for name in names:
        events = acc.Images(f"pictures/{name}")
        assert [e.step for e in events] == [1, 2]  # after each validation, none for the sanity check
        for e in events:
            assert (e.width, e.height) == (3 * 48 + 2 * 4, 48)
            img = np.asarray(Image.open(io.BytesIO(e.encoded_image_string)).convert("RGB"))
            assert img.shape == (48, 152, 3) and _non_white(img) > 3 * 60  # drawn in all three views
    chunk = np.asarray(Image.open(io.BytesIO(acc.Images("pictures/action_chunk")[-1].encoded_image_string)).convert("RGB"))
    assert (chunk == raster.RED).all(axis=-1).any() and (chunk == raster.BLACK).all(axis=-1).any()  # predicted, demonstrated


def test_pictures_follow_the_stages_of_the_policy(store):
    dm = EpisodeDataModule(str(store), batch_size=8, val_ratio=0.34, seed=0, num_workers=0)
    dm.setup("fit")
    obs, action, raw = validation_window(dm.val_dataset, 0)
    cb = ValidationPictures(panel_size=40)
    dp3 = cb.pictures(_policy(), obs, action, raw)
    assert sorted(dp3) == ["action_chunk", "cloud_denoised", "cloud_raw"]  # DP3's identity frame: no canonical cloud
    bare = cb.pictures(_policy(denoiser=None), obs, action, raw)
    assert sorted(bare) == ["action_chunk", "cloud_raw"]
    vn = cb.pictures(_policy(encoder=SMALL_VN), obs, action, raw)
    assert sorted(vn) == ["action_chunk", "cloud_canonical", "cloud_denoised", "cloud_raw"]
    assert all(img.shape == (40, 3 * 40 + 8, 3) and img.dtype == np.uint8 for img in vn.values())
    # 64 raw points vs the denoiser's 32: the raw picture has more ink
    assert _non_white(vn["cloud_raw"]) > _non_white(vn["cloud_denoised"]) > 0
    with pytest.raises(UserInputError, match=r"sample_index 99 is outside the validation set \(\d+ windows\)"):
        validation_window(dm.val_dataset, 99)


def test_pictures_read_the_raw_cloud_from_the_store_when_the_loader_serves_the_denoiser_cache(store, tmp_path):
    dm = EpisodeDataModule(str(store), batch_size=8, val_ratio=0.34, seed=0, num_workers=0,
                           denoise_cache=str(tmp_path / "cache"))
    dm.setup("fit")
    dm.attach_denoiser(FarthestPointSampler(32))
    obs, _, raw = validation_window(dm.val_dataset, 0)
    assert obs["point_cloud"].shape[-2] == 0 and obs["denoised_point_cloud"].shape[-2] == 32  # what the loader serves
    assert raw.shape == (2, 64, 3) and np.isfinite(raw).all()


# ---------------------------------------------------------------------------------------- equiform data view
def test_data_view_png_has_one_row_per_frame_and_shows_cloud_and_end_effector(tmp_path, capsys):
    store = write_synthetic_store(tmp_path / "s.zarr", n_episodes=2, episode_length=12, n_points=64)
    out = tmp_path / "frames.png"
    run_data_command(["view", str(store), "--out", str(out), "--episode", "1", "--frames", "3"])
    assert f"{out}: episode 1, steps [0, 6, 11] (584x584 px)" in capsys.readouterr().out
    img = np.asarray(Image.open(out).convert("RGB"))
    assert img.shape == (3 * 192 + 2 * 4, 3 * 192 + 2 * 4, 3)
    for row in range(3):
        for col in range(3):
            cell = img[row * 196 : row * 196 + 192, col * 196 : col * 196 + 192]
            assert (cell == raster.BLUE).all(axis=-1).sum() >= 25  # the end-effector marker (7x7 minus outline)
            reddish = (cell[..., 0] > 100) & (cell[..., 1] < 60) & (cell[..., 2] < 60)  # the store's red cube
            assert reddish.sum() > 40
    other = tmp_path / "other.png"
    run_data_command(["view", str(store), "--out", str(other), "--episode", "0", "--frames", "3"])
    assert not np.array_equal(np.asarray(Image.open(other).convert("RGB")), img)  # another episode, another picture


def test_data_view_bad_flags_are_clear_errors(tmp_path):
    store = write_synthetic_store(tmp_path / "s.zarr", n_episodes=2, episode_length=12, n_points=16)
    out = str(tmp_path / "f.png")
    with pytest.raises(UserInputError, match=r"--episode 2: '.*s.zarr' has 2 episodes \(valid: 0..1\)"):
        run_data_command(["view", str(store), "--out", out, "--episode", "2"])
    with pytest.raises(UserInputError, match=r"--frames 13: episode 0 of '.*' has only 12 steps"):
        run_data_command(["view", str(store), "--out", out, "--frames", "13"])
    with pytest.raises(UserInputError, match=r"expected a .png file name, got suffix '.jpg'"):
        run_data_command(["view", str(store), "--out", str(tmp_path / "f.jpg")])
    with pytest.raises(UserInputError, match="folder .* does not exist"):
        run_data_command(["view", str(store), "--out", str(tmp_path / "no" / "f.png")])
    assert not (tmp_path / "f.png").exists()
