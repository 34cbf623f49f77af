"""The denoiser cache: cached batches equal inline ones; invalidation, resume, corruption, zip."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
import zarr
from helpers import REPO, write_synthetic_store
from policy_helpers import small_model_config

from datamodules import EpisodeDataModule
from datamodules.denoise_cache import (
    DENOISED_ARRAY,
    DenoiseCache,
    cache_directory,
)
from datamodules.store import ZarrEpisodeStore
from equiform import EquiFormPolicy
from equiform.model.policy import DENOISED_KEY
from equiform.model.schema import get_schema
from equiform.stages.denoisers import GeometricDenoiser

NUM_POINTS = 64  # denoised points per cloud (the stores hold 200)
DENOISER = {"class_path": "equiform.stages.GeometricDenoiser", "init_args": {"num_points": NUM_POINTS, "k": 16}}


@pytest.fixture
def store(tmp_path: Path) -> Path:
    return write_synthetic_store(tmp_path / "s.zarr", n_episodes=4, episode_length=30, n_points=200)


def _policy():
    return EquiFormPolicy.from_config(small_model_config(denoiser=DENOISER))


class _Calls:
    """Counts the clouds a real denoiser module is run on (a forward hook, nothing replaced)."""

    def __init__(self, module: torch.nn.Module) -> None:
        self.clouds = 0
        module.register_forward_hook(self._hook)

    def _hook(self, module: torch.nn.Module, args: tuple, out: torch.Tensor) -> None:
        self.clouds += out.reshape(-1, *out.shape[-2:]).shape[0]


def _dm(path: Path, cache: str | None, **kw) -> EpisodeDataModule:
    dm = EpisodeDataModule(str(path), batch_size=8, val_ratio=0.25, denoise_cache=cache, **kw)
    dm.setup("fit")
    return dm


def test_cached_batches_equal_inline_batches(store: Path, tmp_path: Path) -> None:
    policy = _policy()
    calls = _Calls(policy.stages.denoiser)
    cached, inline = _dm(store, str(tmp_path / "cache")), _dm(store, None)
    assert cached.attach_denoiser(policy.stages.denoiser) is not None
    filled = calls.clouds
    assert filled == 4 * 30  # every stored frame once, at attach
    assert inline.attach_denoiser(policy.stages.denoiser) is None  # "off": inline
    policy.fit_normalizer(cached.normalizer_samples(64))
    ref = _policy()
    ref.load_state_dict(policy.state_dict())
    ref.fit_normalizer(inline.normalizer_samples(64))  # inline: the denoiser runs on the windows' clouds
    fitted, expected_fit = policy.normalizer.state_dict(), ref.normalizer.state_dict()
    assert fitted.keys() == expected_fit.keys()
    assert all(torch.equal(fitted[k], expected_fit[k]) for k in fitted)
    n_batches = 0
    for loader_a, loader_b in ((cached.train_dataloader(), inline.train_dataloader()),
                               (cached.val_dataloader(), inline.val_dataloader())):
        for a, b in zip(loader_a, loader_b, strict=True):
            assert a["obs"]["point_cloud"].shape[-2] == 0  # the raw cloud is not decoded on the cached path
            assert b["obs"]["point_cloud"].shape[-2] == 200 and DENOISED_KEY not in b["obs"]
            before = calls.clouds
            seen = policy.denoised_points(policy.stages, a["obs"])
            assert calls.clouds == before  # served from the cache: the denoiser did not run
            expected = policy.denoised_points(policy.stages, b["obs"])
            assert calls.clouds == before + expected.shape[0] * expected.shape[1]
            assert seen.shape == (a["action"].shape[0], 2, NUM_POINTS, 3) and seen.dtype == torch.float32
            assert torch.equal(seen, expected)
            for key in ("eef_pos", "eef_rot", "gripper"):
                assert torch.equal(a["obs"][key], b["obs"][key])
            assert torch.equal(a["action"], b["action"])
            if n_batches < 2:  # the whole loss too, on the first batches (same diffusion noise)
                torch.manual_seed(0)
                loss_a = policy._losses(policy.stages, a)["loss"]
                torch.manual_seed(0)
                loss_b = policy._losses(policy.stages, b)["loss"]
                assert torch.equal(loss_a, loss_b)
            n_batches += 1
    assert n_batches >= 3


def test_second_attach_reuses_the_cache(store: Path) -> None:
    policy = _policy()
    first = _dm(store, "auto").attach_denoiser(policy.stages.denoiser)
    assert first is not None and first.parent == store.parent / "s.zarr.cache"
    assert not (store / "s.zarr.cache").exists() and first.exists()  # beside the store, never inside
    fresh = _policy()
    calls = _Calls(fresh.stages.denoiser)
    assert _dm(store, "auto").attach_denoiser(fresh.stages.denoiser) == first
    assert calls.clouds == 0


def test_changed_settings_or_store_invalidate_the_cache(store: Path, tmp_path: Path) -> None:
    cache = str(tmp_path / "cache")
    base = _dm(store, cache)
    path_16 = base.attach_denoiser(GeometricDenoiser(k=16, num_points=NUM_POINTS))
    frames_16 = base.train_dataset[3]["obs"][DENOISED_KEY]
    other = GeometricDenoiser(k=8, num_points=NUM_POINTS)
    calls = _Calls(other)
    dm = _dm(store, cache)
    path_8 = dm.attach_denoiser(other)
    assert path_8 != path_16 and calls.clouds == 4 * 30
    frames_8 = dm.train_dataset[3]["obs"][DENOISED_KEY]
    assert not torch.equal(frames_8, frames_16)
    # the same store path and shape, other content: a different key, recomputed, equal to inline
    write_synthetic_store(store, n_episodes=4, episode_length=30, n_points=200, seed=7)
    again = GeometricDenoiser(k=16, num_points=NUM_POINTS)
    calls = _Calls(again)
    dm = _dm(store, cache)
    path_new = dm.attach_denoiser(again)
    assert path_new != path_16 and calls.clouds == 4 * 30
    item = dm.train_dataset[3]
    inline = _dm(store, None).train_dataset[3]["obs"]["point_cloud"]
    assert torch.equal(item["obs"][DENOISED_KEY], again(inline))


def test_a_cache_with_a_foreign_key_is_rebuilt(store: Path, tmp_path: Path) -> None:
    den = GeometricDenoiser(num_points=NUM_POINTS)
    path = _dm(store, str(tmp_path)).attach_denoiser(den)
    group = zarr.open_group(str(path), mode="r+")
    key = dict(group.attrs["key"])
    key["denoiser"] = {**key["denoiser"], "settings": {**key["denoiser"]["settings"], "k": 3}}
    group.attrs["key"] = key  # e.g. a file copied from another cache
    calls = _Calls(den)
    dm = _dm(store, str(tmp_path))
    assert dm.attach_denoiser(den) == path and calls.clouds == 4 * 30
    assert zarr.open_group(str(path), mode="r").attrs["key"]["denoiser"]["settings"]["k"] == 16


def _cache(store: Path, directory: Path, chunk_frames: int = 16) -> DenoiseCache:
    return DenoiseCache(ZarrEpisodeStore(store), get_schema("mimicgen"), GeometricDenoiser(num_points=NUM_POINTS),
                        directory, chunk_frames=chunk_frames)


def test_corrupted_or_missing_chunks_are_recomputed(store: Path, tmp_path: Path) -> None:
    reference = _cache(store, tmp_path / "ref").load()
    cache = _cache(store, tmp_path / "c")
    cache.load()
    group = zarr.open_group(str(cache.path), mode="r+")
    bad = np.asarray(group[DENOISED_ARRAY][16:32]).copy()
    bad[0, 0, 0] += 1e-3  # decodes fine, but its bytes no longer match the chunk's CRC
    group[DENOISED_ARRAY][16:32] = bad
    chunk_files = sorted((cache.path / DENOISED_ARRAY).glob("[0-9]*"))
    os.remove(chunk_files[-1])  # the last chunk file deleted: reads as zeros
    (cache.path / DENOISED_ARRAY / "3.0.0").write_bytes(b"garbage")  # a chunk that does not decode
    again = _cache(store, tmp_path / "c")
    frames = again.load()
    assert again.filled_chunks == 3
    assert np.array_equal(frames, reference)
    assert _cache(store, tmp_path / "c").load() is not None and _cache(store, tmp_path / "c").status() == (8, 8)


_KILL_AFTER = """
import os, signal
from pathlib import Path
from datamodules.denoise_cache import DenoiseCache
from datamodules.store import ZarrEpisodeStore
from equiform.model.schema import get_schema
from equiform.stages.denoisers import GeometricDenoiser
def progress(done, total):
    if done >= 3 * 16:
        os.kill(os.getpid(), signal.SIGKILL)  # killed mid-fill, after the 3rd chunk is marked
cache = DenoiseCache(ZarrEpisodeStore(Path({store!r})), get_schema("mimicgen"), GeometricDenoiser(num_points={num_points}),
                     Path({directory!r}), chunk_frames=16)  # as _cache builds it
cache.load(progress=progress)
"""


@pytest.mark.slow  # a subprocess (torch import)
def test_an_interrupted_fill_resumes(store: Path, tmp_path: Path) -> None:
    directory = tmp_path / "c"
    script = _KILL_AFTER.format(store=str(store), directory=str(directory), num_points=NUM_POINTS)
    proc = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    cache = _cache(store, directory)
    assert cache.status() == (3, 8)  # 120 frames in chunks of 16: 3 complete, 5 to go
    frames = cache.load()
    assert cache.filled_chunks == 5
    assert np.array_equal(frames, _cache(store, tmp_path / "ref").load())


def test_zip_store_gets_its_cache_beside_it(store: Path, tmp_path: Path) -> None:
    zipped = tmp_path / "s.zarr.zip"
    with zipfile.ZipFile(zipped, "w") as zf:
        for root, _, files in os.walk(store):
            for f in files:
                full = os.path.join(root, f)
                zf.write(full, os.path.relpath(full, store))
    digest = hashlib.sha256(zipped.read_bytes()).hexdigest()
    den = GeometricDenoiser(num_points=NUM_POINTS)
    dm = _dm(zipped, "auto")
    path = dm.attach_denoiser(den)
    assert path is not None and path.parent == cache_directory(zipped, "auto") == tmp_path / "s.zarr.zip.cache"
    assert hashlib.sha256(zipped.read_bytes()).hexdigest() == digest  # the zip is untouched
    inline = _dm(zipped, None).train_dataset
    for i in (0, 7, len(inline) - 1):  # padded windows at both episode edges included
        assert torch.equal(dm.train_dataset[i]["obs"][DENOISED_KEY], den(inline[i]["obs"]["point_cloud"]))


@pytest.mark.slow  # three `equiform` subprocesses
def test_cli_fills_the_cache_fit_reads(store: Path, tmp_path: Path) -> None:
    config = tmp_path / "fit.yaml"
    config.write_text(json.dumps({"model": {"denoiser": DENOISER}, "data": {"path": str(store)}}))
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    flags = subprocess.run([sys.executable, "-m", "equiform.cli", "data", "denoise", str(store), "--k", "16",
                            "--num-points", str(NUM_POINTS)], cwd=REPO, env=env, capture_output=True, text=True,
                           timeout=300)
    assert flags.returncode == 0, flags.stderr
    assert "120 frames" in flags.stdout and "chunk(s) computed now" in flags.stdout
    from_config = subprocess.run([sys.executable, "-m", "equiform.cli", "data", "denoise", "--config", str(config)],
                                 cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert from_config.returncode == 0, from_config.stderr
    assert "already complete" in from_config.stdout  # the same key: flags and config name one denoiser
    policy = _policy()
    calls = _Calls(policy.stages.denoiser)
    path = _dm(store, "auto").attach_denoiser(policy.stages.denoiser)
    assert calls.clouds == 0 and str(path) in flags.stdout
    bad = subprocess.run([sys.executable, "-m", "equiform.cli", "data", "denoise", str(store), "--k", "0"],
                         cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "k must be >= 1" in bad.stderr


# --- the speed work behind it: same contracts as the straightforward paths ----------------------

from equiform.geometry.neighbors import knn  # noqa: E402
from equiform.geometry.normals import estimate_normals  # noqa: E402
from equiform.runtime import numba_installed  # noqa: E402


@pytest.mark.skipif(not numba_installed(), reason="numba not installed")
def test_knn_backends_agree_bit_for_bit() -> None:
    g = torch.Generator().manual_seed(0)
    r = torch.arange(5.0)
    grid = torch.stack(torch.meshgrid(r, r, r, indexing="ij"), dim=-1).reshape(1, -1, 3)
    grid = grid[:, torch.randperm(125, generator=g)]  # exact ties everywhere
    dup = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [0, 0, 0], [1, 0, 0]]])
    cases = [(grid, grid, k) for k in (1, 7, 19, 27, 125)] + [(dup, dup, 4)]
    for dtype in (torch.float32, torch.float64):
        pts = torch.rand(3, 1024, 3, generator=g, dtype=torch.float64).to(dtype) * torch.tensor([0.6, 0.6, 0.3]).to(dtype)
        cases += [(pts, pts, 16), (pts[:, :77], pts, 11), (pts.round(decimals=1), pts.round(decimals=1), 16),
                  (pts[:, :256], pts[:, :256], 10), (pts[:, :300].round(decimals=1), pts[:, :300].round(decimals=1), 12)]
        # a flat scene of 5,000 points (most blocks culled), queries from another cloud, other widths
        flat = torch.rand(1, 5000, 3, generator=g, dtype=torch.float64).to(dtype) * torch.tensor([0.8, 0.8, 0.01]).to(dtype)
        cases += [(flat, flat, 16), (pts[:1], flat, 5), (flat[:, :700], pts[:1], 9)]
        for width in (1, 2, 5):
            cloud = torch.randn(2, 333, width, generator=g, dtype=torch.float64).to(dtype)
            cases += [(cloud, cloud, 8), (cloud[:, :40], cloud, 333)]
    for query, points, k in cases:
        d_t, i_t = knn(query, points, k, backend="torch")
        d_n, i_n = knn(query, points, k, backend="numba")
        assert torch.equal(i_t, i_n) and torch.equal(d_t, d_n), (tuple(query.shape), k, query.dtype)
        # any start list gives the same result: the answer itself, another cloud's answer, random
        # indices with repeats and out-of-range ones, fewer or more candidates than k
        (b, m), n = query.shape[:2], points.shape[1]
        moved = knn(query + 0.01 * torch.randn(query.shape, generator=g, dtype=query.dtype), points, k)[1]
        noise = torch.randint(-3, n + 3, (b, m, k + 2), generator=g)
        for start in (i_t, moved, noise, noise[..., : max(1, k // 2)]):
            d_s, i_s = knn(query, points, k, backend="numba", start=start)
            assert torch.equal(i_t, i_s) and torch.equal(d_t, d_s), (tuple(query.shape), k, tuple(start.shape))
    assert knn(dup, dup, 4, backend="numba")[1][0].tolist() == [[0, 2, 1, 3], [1, 3, 0, 2], [0, 2, 1, 3], [1, 3, 0, 2]]
    # gradients of the distances flow as on the torch path
    q = torch.rand(2, 30, 3, generator=g, dtype=torch.float64, requires_grad=True)
    d, _ = knn(q, q.detach(), 5, backend="numba")
    d.sum().backward()
    assert q.grad is not None and float(q.grad.abs().sum()) > 0


def test_closed_form_normals_match_eigh() -> None:
    g = torch.Generator().manual_seed(1)
    noisy = torch.rand(4, 512, 3, generator=g, dtype=torch.float64) * torch.tensor([0.4, 0.4, 0.01], dtype=torch.float64)
    line = torch.linspace(0, 1, 40, dtype=torch.float64)[None, :, None] * torch.tensor([0.2, -0.5, 0.7], dtype=torch.float64)
    disk = torch.randn(1, 200, 3, generator=g, dtype=torch.float64) * torch.tensor([1.0, 1.0, 1e-3], dtype=torch.float64)
    for cloud in (noisy, noisy.float(), disk, disk.float()):
        _, idx = knn(cloud, cloud, 16)
        ours, ref = estimate_normals(cloud, idx), estimate_normals(cloud, idx, method="eigh")
        tol = 1e-4 if cloud.dtype == torch.float32 else 1e-9
        assert float((ours.normals - ref.normals).abs().max()) < tol  # same sign rule, same vectors
        scale = float(ref.eigenvalues.abs().max())
        assert float((ours.eigenvalues - ref.eigenvalues).abs().max()) < tol * scale
    for cloud in (line, line.float()):  # two zero eigenvalues: any perpendicular is right
        _, idx = knn(cloud, cloud, 8)
        normals = estimate_normals(cloud, idx).normals.double()
        direction = torch.tensor([0.2, -0.5, 0.7], dtype=torch.float64) / torch.tensor([0.2, -0.5, 0.7]).norm()
        assert float((normals @ direction).abs().max()) < (1e-6 if cloud.dtype == torch.float32 else 1e-13)
        assert float((normals.norm(dim=-1) - 1).abs().max()) < 1e-6
    zeros = torch.zeros(1, 10, 3)
    _, idx = knn(zeros, zeros, 4)
    assert torch.equal(estimate_normals(zeros, idx).normals, torch.tensor([0.0, 0.0, 1.0]).expand(1, 10, 3))


def test_denoiser_output_of_a_cloud_does_not_depend_on_its_batch() -> None:
    # what makes a per-frame cache equal the inline batch: bit-identical per cloud
    g = torch.Generator().manual_seed(2)
    clouds = torch.rand(6, 400, 3, generator=g) * torch.tensor([0.6, 0.6, 0.3]) + 0.003 * torch.randn(6, 400, 3, generator=g)
    den = GeometricDenoiser(num_points=100)
    together = den(clouds)
    assert all(torch.equal(together[i], den(clouds[i : i + 1])[0]) for i in range(6))
    assert torch.equal(together[2:5], den(clouds[2:5]))
