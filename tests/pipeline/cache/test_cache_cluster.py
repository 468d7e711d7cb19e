"""``cache-queries --scheduler`` on a cluster started with dask's own command line (a
scheduler and two workers, separate processes over loopback), with a worker killed mid-build."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from cache_testing import REPO, cache_args, checksums
from distributed import Client


def wait_for(predicate, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def test_a_worker_killed_mid_build_is_replaced_and_the_store_is_unchanged(
        store, base_ckpt, shards, tmp_path):
    dask = str(Path(sys.executable).with_name("dask"))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    scheduler_file = tmp_path / "scheduler.json"
    common = {"cwd": REPO, "env": env, "start_new_session": True,
              "stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
    procs: dict[str, subprocess.Popen] = {}
    try:
        procs["scheduler"] = subprocess.Popen(
            [dask, "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
             "--scheduler-file", str(scheduler_file)], **common)
        wait_for(scheduler_file.is_file, 60, "the scheduler")
        address = json.loads(scheduler_file.read_text())["address"]
        for name in ("w0", "w1"):
            procs[name] = subprocess.Popen(
                [dask, "worker", address, "--name", name, "--nthreads", "1", "--no-nanny",
                 "--no-dashboard", "--host", "127.0.0.1", "--local-directory",
                 str(tmp_path / name)], **common)
        with Client(address, timeout=60) as client:
            client.wait_for_workers(2, timeout=120)
            out = tmp_path / "cache"
            build = subprocess.Popen(
                [sys.executable, "-m", "pipeline.cli",
                 *cache_args(out, base_ckpt, shards, "--scheduler", address)], **common)
            procs["build"] = build

            def busy_worker() -> str | None:
                for worker, keys in client.processing().items():
                    if keys:
                        return client.scheduler_info()["workers"][worker]["name"]
                return None

            victim: list[str] = []
            wait_for(lambda: victim.append(busy_worker()) or victim[-1] is not None, 120,
                     "a worker running a part")
            procs[victim[-1]].send_signal(signal.SIGKILL)
            procs[victim[-1]].wait()
            assert build.wait(timeout=600) == 0
            assert len(client.scheduler_info()["workers"]) == 1
        assert checksums(out / "50_60" / "val.zarr") == checksums(store)
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
