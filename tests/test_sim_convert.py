"""`equiform data convert`: robomimic/MimicGen HDF5 (our recorder) -> zarr; bad files."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch

pytest.importorskip("equiform.sim.tasks", reason="needs the sim extra: pip install -e '.[sim]'")
h5py = pytest.importorskip("h5py")

from datamodules.store import ZarrEpisodeStore  # noqa: E402
from equiform.data.mimicgen import convert_hdf5, write_robomimic_hdf5  # noqa: E402
from equiform.errors import UserInputError  # noqa: E402
from equiform.model.processor import action_from_raw  # noqa: E402
from equiform.model.schema import ROTATION_ENCODINGS_ATTR, get_schema  # noqa: E402
from equiform.sim.actions import delta_from_pose_action  # noqa: E402


@pytest.mark.slow
def test_convert_recorded_hdf5_matches_generate_schema_and_source_actions(tmp_path):
    src = tmp_path / "lift.hdf5"
    kept = write_robomimic_hdf5(src, "lift", seeds=[0, 1])
    assert len(kept) == 2
    out = tmp_path / "lift.zarr"
    r = subprocess.run([sys.executable, "-m", "equiform.cli", "data", "convert", str(src), str(out), "--workers", "2"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    store = ZarrEpisodeStore(out)
    assert store.num_episodes == 2
    schema = get_schema("mimicgen")
    assert store.attrs[ROTATION_ENCODINGS_ATTR] == {"action": "rot6d_rows", "robot0_eef_quat": "quat_xyzw"}
    schema.validate_shapes({k: store.shape(k)[1:] for k in schema.keys()}, source=str(out))
    assert store.shape("point_cloud")[1:] == (1024, 3) and store.shape("action")[1:] == (10,)
    with h5py.File(src, "r") as f:
        for i in range(2):
            lo, hi = store.episode_range(i)
            source = np.asarray(f[f"data/demo_{i}/actions"])
            pos, quat = store.read("robot0_eef_pos", lo, hi), store.read("robot0_eef_quat", lo, hi)
            # the store holds rot6d rows (the ecosystem's convention) and says so; the simulator's
            # helpers take the policy layout (columns)
            stored = store.read("action", lo, hi)
            actions = action_from_raw(schema.with_encodings(store.attrs[ROTATION_ENCODINGS_ATTR]), stored, torch.float64).numpy()
            back = np.stack([delta_from_pose_action(a, p, q) for a, p, q in zip(actions, pos, quat)])
            assert np.abs(back - source).max() < 1e-3


def test_convert_rejects_unreadable_and_wrong_layout_files(tmp_path):
    text = tmp_path / "notes.hdf5"
    text.write_text("not hdf5")
    with pytest.raises(UserInputError, match=r"notes\.hdf5': cannot read as HDF5"):
        convert_hdf5(text, tmp_path / "a.zarr")
    wrong = tmp_path / "wrong.hdf5"
    with h5py.File(wrong, "w") as f:
        f.create_group("observations")
    with pytest.raises(UserInputError, match=r"no 'data' group; expected the robomimic layout"):
        convert_hdf5(wrong, tmp_path / "b.zarr")
    no_actions = tmp_path / "no_actions.hdf5"
    with h5py.File(no_actions, "w") as f:
        d = f.create_group("data")
        d.attrs["env_args"] = '{"env_name": "Stack_D1"}'
        d.create_group("demo_0").create_dataset("states", data=np.zeros((3, 5)))
    with pytest.raises(UserInputError, match=r"data/demo_0 has no 'actions'"):
        convert_hdf5(no_actions, tmp_path / "c.zarr")
    r = subprocess.run([sys.executable, "-m", "equiform.cli", "data", "convert", str(wrong), str(tmp_path / "d.zarr")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "no 'data' group" in r.stderr and "Traceback" not in r.stderr
