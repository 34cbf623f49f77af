"""The policy server and client (equiform/serve/): served actions equal in-process ones, every bad
request is refused with a reply and the server keeps serving, nothing received is unpickled, the
token, a client that survives a server restart."""

from __future__ import annotations

import pickle
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import torch

pytest.importorskip("websockets", reason="needs the serve extra: pip install -e '.[serve]'")

from websockets.sync.client import connect  # noqa: E402

from equiform.model.policy import EquiFormPolicy  # noqa: E402
from equiform.serve.client import PolicyClient, RequestRefused, ServerUnavailable  # noqa: E402
from equiform.serve.protocol import PROTOCOL_VERSION, pack, unpack  # noqa: E402
from equiform.rng import episode_generator_seed  # noqa: E402
from equiform.serve.server import PolicyServer  # noqa: E402

CKPT = Path(__file__).resolve().parent / "fixtures" / "pre_layout_run" / "checkpoints" / "last.ckpt"  # a tiny trained policy


@pytest.fixture(scope="module")
def policy() -> EquiFormPolicy:
    return EquiFormPolicy.load_checkpoint_safely(str(CKPT))


def observation(seed: int = 0) -> dict[str, np.ndarray]:
    g = np.random.default_rng(seed)
    quat = np.zeros((2, 4), dtype=np.float32)
    quat[:, 3] = 1.0
    return {"point_cloud": (0.1 * g.standard_normal((2, 128, 3))).astype(np.float32),
            "robot0_eef_pos": (0.1 * g.standard_normal((2, 3))).astype(np.float32),
            "robot0_eef_quat": quat, "robot0_gripper_qpos": np.full((2, 2), 0.02, dtype=np.float32)}


@pytest.fixture()
def server(policy):
    srv = PolicyServer(policy, name="fixture", threads=1)
    srv.start("127.0.0.1", 0)
    yield srv
    srv.stop()


def in_process(policy, obs, seed: int, episode: int) -> np.ndarray:
    g = torch.Generator().manual_seed(episode_generator_seed(seed, episode))
    return np.asarray(policy.predict_action(obs, generator=g), dtype=np.float64)


def test_served_actions_equal_in_process_actions_for_the_same_seed_and_episode(policy, server):
    obs = observation()
    with PolicyClient(f"ws://127.0.0.1:{server.port}") as client:
        client.reset(seed=7, episode=3)
        first, second = client.act(obs), client.act(obs)
        client.reset(seed=7, episode=3)
        again = client.act(obs)
        client.reset(seed=7, episode=4)
        other = client.act(obs)
        assert np.array_equal(client.act_async(obs).result(timeout=60).shape, first.shape)
        info = client.info()
    g = torch.Generator().manual_seed(episode_generator_seed(7, 3))
    with torch.no_grad():
        expected = [np.asarray(policy.predict_action(obs, generator=g), dtype=np.float64) for _ in range(2)]
    assert np.array_equal(first, expected[0]) and np.array_equal(second, expected[1])  # the sampler's state carries on
    assert np.array_equal(again, first) and not np.array_equal(other, first)
    assert info["observation_keys"] == list(policy.schema.observation_keys()) and info["n_obs_steps"] == 2


def test_warm_up_runs_one_inference_and_leaves_the_sessions_samplers_alone(policy, server):
    assert server.warm_up() > 0
    with PolicyClient(f"ws://127.0.0.1:{server.port}") as client:
        client.reset(seed=5, episode=1)
        got = client.act(observation())
        server.warm_up()  # between two requests of an episode, too
        second = client.act(observation())
        info = client.info()
    g = torch.Generator().manual_seed(episode_generator_seed(5, 1))
    with torch.no_grad():
        expected = [np.asarray(policy.predict_action(observation(), generator=g), dtype=np.float64) for _ in range(2)]
    assert np.array_equal(got, expected[0]) and np.array_equal(second, expected[1])
    assert info["observed_cloud"] is None  # the fixture was trained before checkpoints recorded their clouds


def raw(server, payload: bytes | str) -> dict:
    with connect(f"ws://127.0.0.1:{server.port}") as ws:
        ws.send(payload)
        return msgpack.unpackb(ws.recv(timeout=60), raw=False, strict_map_key=False)


class Boom:
    ran = False

    def __reduce__(self):
        return (Boom._explode, ())

    @staticmethod
    def _explode():
        Boom.ran = True
        return "exploded"


def bad_requests() -> dict[str, bytes | str]:
    good = observation()
    wrong_shape = {**good, "robot0_eef_pos": good["robot0_eef_pos"][:1]}
    nan = {**good, "point_cloud": good["point_cloud"].copy()}
    nan["point_cloud"][0, 0, 0] = np.nan
    ints = {**good, "robot0_gripper_qpos": np.zeros((2, 2), dtype=np.int64)}
    missing = {k: v for k, v in good.items() if k != "robot0_eef_quat"}
    act = pack({"type": "act", "obs": good})
    return {
        "shape": pack({"type": "act", "obs": wrong_shape}),
        "nan": pack({"type": "act", "obs": nan}),
        "dtype": pack({"type": "act", "obs": ints}),
        "missing key": pack({"type": "act", "obs": missing}),
        "truncated": act[: len(act) // 2],
        "version": msgpack.packb({"v": PROTOCOL_VERSION + 1, "type": "info"}),
        "text frame": "hello",
        "pickle": pickle.dumps({"type": "act", "obs": Boom()}),
        "extension type": msgpack.packb({"v": PROTOCOL_VERSION, "type": "act", "obs": msgpack.ExtType(1, b"x")}),
        "unknown type": pack({"type": "train"}),
        "bad reset": pack({"type": "reset", "seed": -1}),
        "array bytes": msgpack.packb({"v": PROTOCOL_VERSION, "type": "act",
                                      "obs": {"point_cloud": {"__ndarray__": 1, "dtype": "float32", "shape": [2, 128, 3], "data": b"12"}}}),
    }


@pytest.mark.parametrize("case", list(bad_requests()))
def test_a_malformed_request_gets_an_error_reply_and_no_action_and_the_server_keeps_serving(server, case):
    reply = raw(server, bad_requests()[case])
    assert reply["ok"] is False and "action" not in reply and "\n" not in reply["error"], reply
    assert not Boom.ran  # nothing received is unpickled
    with PolicyClient(f"ws://127.0.0.1:{server.port}") as client:
        assert client.act(observation()).shape[0] > 0


def test_an_oversized_message_closes_that_connection_only(policy):
    srv = PolicyServer(policy, max_message_bytes=10_000)
    srv.start("127.0.0.1", 0)
    try:
        with PolicyClient(f"ws://127.0.0.1:{srv.port}", max_message_bytes=10**7) as client:
            with pytest.raises(ServerUnavailable, match=f"policy server ws://127.0.0.1:{srv.port}"):
                client.act({**observation(), "point_cloud": np.zeros((2, 4096, 3), dtype=np.float32)})
            client.info()  # reconnects
    finally:
        srv.stop()


def test_a_token_is_required_when_set(policy):
    srv = PolicyServer(policy, token="s3cret")
    srv.start("127.0.0.1", 0)
    try:
        with pytest.raises(RequestRefused, match="missing or wrong token"):
            PolicyClient(f"ws://127.0.0.1:{srv.port}").info()
        with pytest.raises(RequestRefused, match="missing or wrong token"):
            PolicyClient(f"ws://127.0.0.1:{srv.port}", token="guess").act(observation())
        assert PolicyClient(f"ws://127.0.0.1:{srv.port}", token="s3cret").info()["name"] == "policy"
    finally:
        srv.stop()


def test_the_client_reports_an_outage_and_recovers_when_the_server_is_back(policy):
    port = free_port()
    srv = PolicyServer(policy)
    srv.start("127.0.0.1", port)
    client = PolicyClient(f"ws://127.0.0.1:{port}", timeout_s=5)
    assert client.act(observation()).shape[0] > 0
    srv.stop()
    with pytest.raises(ServerUnavailable, match=f"ws://127.0.0.1:{port}"):
        client.act(observation())
    srv = PolicyServer(policy)
    srv.start("127.0.0.1", port)
    try:
        assert client.act(observation()).shape[0] > 0
    finally:
        client.close()
        srv.stop()


class SlowPolicy:
    """The fixture policy, ``delay_s`` slower per chunk: a request stays in flight long enough to
    kill a peer in the middle of it."""

    def __init__(self, policy: EquiFormPolicy, delay_s: float) -> None:
        self._policy, self._delay_s = policy, delay_s

    def eval(self) -> SlowPolicy:
        self._policy.eval()
        return self

    def predict_action(self, *args, **kwargs):
        time.sleep(self._delay_s)
        return self._policy.predict_action(*args, **kwargs)

    def __getattr__(self, name: str):
        return getattr(self._policy, name)


def test_every_inference_runs_on_the_one_inference_thread_whatever_the_connection(policy):
    # the connections' threads never run the policy: the allocator's memory for inference does not
    # grow with the number of clients (benchmarks/serve_load.py measures it)
    threads = []

    class Recording(SlowPolicy):
        def predict_action(self, *args, **kwargs):
            threads.append(threading.current_thread().name)
            return super().predict_action(*args, **kwargs)

    srv = PolicyServer(Recording(policy, delay_s=0.0))
    srv.start("127.0.0.1", 0)
    try:
        srv.warm_up()
        clients = [PolicyClient(f"ws://127.0.0.1:{srv.port}") for _ in range(3)]
        futures = [c.act_async(observation(i)) for i, c in enumerate(clients) for _ in range(2)]
        assert all(f.result(timeout=60).shape[0] > 0 for f in futures)
        for c in clients:
            c.close()
    finally:
        srv.stop()
    assert len(threads) == 7 and set(threads) == {"equiform-inference_0"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_client_killed_mid_request_leaves_the_server_serving(policy, tmp_path):
    srv = PolicyServer(SlowPolicy(policy, delay_s=2.0))
    srv.start("127.0.0.1", 0)
    np.savez(tmp_path / "obs.npz", **observation())
    client_code = (
        "import sys, numpy as np\n"
        "from equiform.serve.client import PolicyClient\n"
        "obs = dict(np.load(sys.argv[2]))\n"
        "c = PolicyClient(sys.argv[1])\n"
        "print('sending', flush=True)\n"
        "c.act(obs)\n"
        "print('answered', flush=True)\n"
    )
    try:
        peer = subprocess.Popen([sys.executable, "-c", client_code, f"ws://127.0.0.1:{srv.port}", str(tmp_path / "obs.npz")],
                                stdout=subprocess.PIPE, text=True)
        assert peer.stdout.readline().strip() == "sending"
        time.sleep(1.0)  # the request is in inference now (2 s)
        peer.kill()
        peer.wait(timeout=30)
        assert peer.stdout.read() == ""  # it died before its answer
        with PolicyClient(f"ws://127.0.0.1:{srv.port}", timeout_s=30) as client:
            assert client.act(observation()).shape[0] > 0  # the next client is served (after the orphaned chunk)
            assert client.info()["name"] == "policy"
    finally:
        srv.stop()


SERVER_CODE = (
    "import sys, time\n"
    "sys.path.insert(0, sys.argv[3])\n"
    "from test_serve import CKPT, SlowPolicy\n"
    "from equiform.model.policy import EquiFormPolicy\n"
    "from equiform.serve.server import PolicyServer\n"
    "srv = PolicyServer(SlowPolicy(EquiFormPolicy.load_checkpoint_safely(str(CKPT)), float(sys.argv[2])))\n"
    "srv.listen('127.0.0.1', int(sys.argv[1])).serve_forever()\n"
)


def serve_in_a_process(port: int, delay_s: float) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", SERVER_CODE, str(port), str(delay_s), str(Path(__file__).parent)])
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:  # until it answers
        try:
            with PolicyClient(f"ws://127.0.0.1:{port}", timeout_s=5) as probe:
                probe.info()
            return proc
        except ServerUnavailable:
            assert proc.poll() is None, "the server process exited"
            time.sleep(0.5)
    proc.kill()
    raise AssertionError("the server process did not answer within 120 s")


def test_a_server_killed_while_the_client_waits_is_reported_and_the_client_recovers_on_restart(policy):
    port = free_port()
    server = serve_in_a_process(port, delay_s=3.0)
    client = PolicyClient(f"ws://127.0.0.1:{port}", timeout_s=60)
    try:
        client.reset(seed=1, episode=0)
        pending = client.act_async(observation())
        time.sleep(1.0)  # the request is in flight
        server.kill()
        server.wait(timeout=30)
        start = time.monotonic()
        with pytest.raises(ServerUnavailable, match=f"policy server ws://127.0.0.1:{port}"):
            pending.result(timeout=60)
        assert time.monotonic() - start < 10  # reported when the connection drops, not at the reply timeout
        with pytest.raises(ServerUnavailable):  # still down: each request says so
            client.act(observation())
        server = serve_in_a_process(port, delay_s=0.0)
        client.reset(seed=1, episode=0)  # a restarted server has no sessions: the robot starts its episode again
        assert np.array_equal(client.act(observation()), in_process(policy, observation(), 1, 0))
    finally:
        client.close()
        server.kill()
        server.wait(timeout=30)


def test_the_wire_format_round_trips_arrays_exactly_and_refuses_other_versions():
    arrays = {"a": np.arange(6, dtype=np.float64).reshape(2, 3), "b": np.array([True, False])}
    back = unpack(pack({"type": "x", "arrays": arrays}))
    assert all(np.array_equal(back["arrays"][k], v) and back["arrays"][k].dtype == v.dtype for k, v in arrays.items())


@pytest.mark.parametrize(
    "args, message",
    [
        ([], "serve: the following arguments are required: --checkpoint"),
        (["--checkpoint", "zoo:lift/full", "--threads", "0"], "--threads must be >= 1, got 0"),
        (["--checkpoint", "zoo:lift/full", "--port", "70000"], "--port must be in 0..65535, got 70000"),
        (["--checkpoint", "nowhere.ckpt"], "no such checkpoint, weights file or entry folder"),
        (["eval", "--task", "lift"], "pass --checkpoint or --server (one of them)"),
        (["eval", "--task", "lift", "--server", "nohost"], "--server 'nohost': expected HOST:PORT"),
    ],
)
def test_serve_mistakes_are_one_line(tmp_path, args, message):
    from helpers import run_equiform

    r = run_equiform(*(args if args[:1] == ["eval"] else ["serve", *args]), cwd=tmp_path)
    assert r.returncode == 2 and message in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr[-2000:]


def test_eval_through_the_server_gives_the_in_process_rollouts():
    """`equiform eval --server`: the same episodes, the same actions (zoo:lift/full, 2 episodes)."""
    pytest.importorskip("equiform.sim.tasks", reason="needs the sim extra: pip install -e '.[sim]'")
    from equiform import zoo
    from equiform.evaluation.evaluate import EvalConfig, evaluate

    srv = PolicyServer(zoo.load("lift/full"), name="zoo:lift/full", threads=1)
    srv.start("127.0.0.1", 0)
    try:
        base = dict(task="lift", episodes=2, max_steps=60, seed=3)
        served = evaluate(EvalConfig(checkpoint=f"server:127.0.0.1:{srv.port}", server=f"127.0.0.1:{srv.port}", **base), progress=False)
    finally:
        srv.stop()
    local = evaluate(EvalConfig(checkpoint="zoo:lift/full", **base), progress=False)
    keys = ("seed", "success", "steps", "progress")
    assert [{k: r.get(k) for k in keys} for r in served["results"]] == [{k: r.get(k) for k in keys} for r in local["results"]]
    assert served["successes"] == local["successes"]


def test_the_robot_example_drives_a_served_policy_from_depth_images():
    """examples/depth_camera_robot.py: depth images + calibrations -> cloud_from_depth -> PolicyClient -> env.step."""
    pytest.importorskip("equiform.sim.tasks", reason="needs the sim extra: pip install -e '.[sim]'")
    from equiform import zoo

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
    try:
        import depth_camera_robot
    finally:
        sys.path.pop(0)
    srv = PolicyServer(zoo.load("lift/full"), name="zoo:lift/full")
    srv.start("127.0.0.1", 0)
    try:
        summary = depth_camera_robot.run(f"127.0.0.1:{srv.port}", "lift", episodes=1, max_steps=16)
    finally:
        srv.stop()
    assert summary["episodes"] == 1 and summary["results"][0]["seed"] == 100000
    assert summary["results"][0]["success"] or summary["results"][0]["steps"] == 16
    # the entry predates recorded clouds: the simulator's box above lift's 0.8 m table, 1,024 points
    assert summary["cloud"] == {"num_points": 1024, "box": {"low": [-0.3, -0.3, 0.8 + 0.02], "high": [0.3, 0.3, 0.8 + 0.62]}}
