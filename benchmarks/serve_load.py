"""Load test of ``equiform serve``: 1, 4 and 8 concurrent clients, round-trip latency, throughput
and the server's resident memory.

Starts ``equiform serve --checkpoint CKPT --threads T`` as its own process on loopback, warms it
(and the clients) up for ``--warm-up`` seconds with one client, then runs one phase per client
count, each ``--phase`` seconds; every client is a :class:`~equiform.serve.client.PolicyClient`
on its own connection and thread, sending ``act`` requests back to back (each client resets its
episode every ``--episode`` requests, as a robot starting a new episode). The server answers one
inference at a time, so with ``c`` clients a request waits for up to ``c - 1`` others: the
round-trip latency grows with ``c`` while the throughput stays that of one inference stream.

The observation is the first window of ``--store`` (a real Stack D1 cloud of 1,024 points) when
given, else :func:`equiform.model.processor.example_observation`. The server's resident set
(``VmRSS`` of its process) is sampled every second from the end of the warm-up to the end.

    python benchmarks/serve_load.py --checkpoint zoo:stack_d1/full --store data/stack_d1.zarr
    python benchmarks/serve_load.py --phase 20 --warm-up 10        # quick look

Prints the machine, a markdown table and the memory summary; ``--out FILE.json`` keeps every number.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no VmRSS for process {pid}")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def observation(info: dict[str, Any], store: str | None) -> dict[str, np.ndarray]:
    from equiform.model.processor import example_observation
    from equiform.model.schema import get_schema

    schema, n_obs = get_schema(info["schema"]), int(info["n_obs_steps"])
    if store is None:
        return example_observation(schema, n_obs, 1024)
    import zarr

    data = zarr.open_group(store, mode="r")["data"]
    return {k: np.asarray(data[k][:n_obs], dtype=np.float32) for k in schema.observation_keys()}


def start_server(checkpoint: str, port: int, threads: int) -> subprocess.Popen:
    from equiform.serve.client import PolicyClient, ServerUnavailable

    proc = subprocess.Popen([sys.executable, "-m", "equiform.cli", "serve", "--checkpoint", checkpoint, "--port", str(port),
                             "--threads", str(threads)], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:  # until it answers (its warm-up comes first)
        if proc.poll() is not None:
            raise RuntimeError(f"equiform serve exited with status {proc.returncode}")
        try:
            with PolicyClient(f"ws://127.0.0.1:{port}", timeout_s=5) as probe:
                probe.info()
            return proc
        except ServerUnavailable:
            time.sleep(0.5)
    proc.kill()
    raise RuntimeError("equiform serve did not answer within 300 s")


def run_clients(url: str, obs: dict[str, np.ndarray], clients: int, seconds: float, episode: int) -> list[tuple[float, float]]:
    """``clients`` threads sending back to back for ``seconds``: every request's (end time, round trip ms)."""
    from equiform.serve.client import PolicyClient

    stop_at = time.monotonic() + seconds
    records: list[tuple[float, float]] = []
    lock = threading.Lock()
    errors: list[BaseException] = []

    def one(index: int) -> None:
        try:
            with PolicyClient(url, timeout_s=120) as client:
                n = 0
                while time.monotonic() < stop_at:
                    if n % episode == 0:
                        client.reset(seed=0, episode=index * 1_000_000 + n // episode)
                    start = time.perf_counter()
                    chunk = client.act(obs)
                    end = time.perf_counter()
                    assert np.isfinite(chunk).all()
                    with lock:
                        records.append((time.monotonic(), (end - start) * 1e3))
                    n += 1
        except BaseException as err:  # reported after the phase
            errors.append(err)

    threads = [threading.Thread(target=one, args=(i,)) for i in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if errors:
        raise RuntimeError(f"{len(errors)} client(s) failed: {errors[0]!r}")
    return records


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", default="zoo:stack_d1/full")
    parser.add_argument("--store", default=None, help="take the observation from this store's first window")
    parser.add_argument("--clients", type=int, nargs="+", default=[1, 4, 8])
    parser.add_argument("--phase", type=float, default=200.0, help="seconds per client count")
    parser.add_argument("--warm-up", type=float, default=60.0, help="seconds of one client before measuring")
    parser.add_argument("--episode", type=int, default=50, help="requests per episode (a reset between)")
    parser.add_argument("--threads", type=int, default=1, help="the server's inference threads")
    parser.add_argument("--out", default=None, help="write every number here (JSON)")
    ns = parser.parse_args()

    from equiform.serve.client import PolicyClient

    port = free_port()
    url = f"ws://127.0.0.1:{port}"
    started = time.monotonic()
    server = start_server(ns.checkpoint, port, ns.threads)
    memory: list[tuple[float, float]] = []
    sampling = threading.Event()
    try:
        with PolicyClient(url) as probe:
            info = probe.info()
        obs = observation(info, ns.store)
        print(f"server up in {time.monotonic() - started:.0f} s; warming up {ns.warm_up:.0f} s", flush=True)
        run_clients(url, obs, 1, ns.warm_up, ns.episode)

        def sample() -> None:
            while not sampling.wait(1.0):
                memory.append((time.monotonic(), rss_mib(server.pid)))

        memory.append((time.monotonic(), rss_mib(server.pid)))
        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        rows = []
        for c in ns.clients:
            t0 = time.monotonic()
            records = run_clients(url, obs, c, ns.phase, ns.episode)
            span = max(r[0] for r in records) - t0
            lat = np.array([r[1] for r in records])
            rows.append({"clients": c, "requests": len(records), "seconds": round(span, 1),
                         "p50_ms": float(np.percentile(lat, 50)), "p99_ms": float(np.percentile(lat, 99)),
                         "throughput_per_s": len(records) / span})
            print(f"{c} client(s): {len(records)} requests, p50 {rows[-1]['p50_ms']:.0f} ms, p99 {rows[-1]['p99_ms']:.0f} ms, "
                  f"{rows[-1]['throughput_per_s']:.2f} requests/s", flush=True)
        sampling.set()
        sampler.join()
        memory.append((time.monotonic(), rss_mib(server.pid)))
    finally:
        server.kill()
        server.wait()

    rss = np.array([m[1] for m in memory])
    mean = float(rss.mean())
    deviation = float(np.abs(rss - mean).max() / mean * 100)
    measured_s = memory[-1][0] - memory[0][0]
    print()
    print(f"{datetime.date.today()}, {cpu_name()}, {os.cpu_count()} logical CPUs, Python {platform.python_version()}; "
          f"`equiform serve --checkpoint {ns.checkpoint} --threads {ns.threads}` on loopback, "
          f"{'a ' + ns.store + ' observation' if ns.store else 'a synthetic observation'} ({obs[next(iter(obs))].shape})")
    print()
    print("| clients | requests | round trip p50 (ms) | p99 (ms) | throughput (requests/s) |")
    print("|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['clients']} | {r['requests']} | {r['p50_ms']:.0f} | {r['p99_ms']:.0f} | {r['throughput_per_s']:.2f} |")
    print()
    print(f"server resident memory over {measured_s / 60:.1f} min after a {ns.warm_up:.0f} s warm-up ({len(rss)} samples): "
          f"mean {mean:.0f} MiB, min {rss.min():.0f}, max {rss.max():.0f}; largest deviation from the mean {deviation:.2f} %")
    if ns.out:
        Path(ns.out).write_text(json.dumps({
            "date": str(datetime.date.today()), "cpu": cpu_name(), "checkpoint": ns.checkpoint, "threads": ns.threads,
            "store": ns.store, "warm_up_s": ns.warm_up, "phase_s": ns.phase, "rows": rows,
            "rss_mib": {"mean": mean, "min": float(rss.min()), "max": float(rss.max()), "max_deviation_pct": deviation,
                        "samples": [[round(t - memory[0][0], 1), round(v, 2)] for t, v in memory]},
        }, indent=2) + "\n")


if __name__ == "__main__":
    main()
