"""One Dask worker per GPU, each pinned to its own device by ``CUDA_VISIBLE_DEVICES``."""

from __future__ import annotations

import os

import pytest
from distributed import Client

from pipeline.cluster import gpu_worker_env, local_gpus, pinned_cluster


def test_one_worker_per_gpu_in_order() -> None:
    assert gpu_worker_env(0) == []
    assert gpu_worker_env(1) == [{"CUDA_VISIBLE_DEVICES": "0"}]
    assert [e["CUDA_VISIBLE_DEVICES"] for e in gpu_worker_env(8)] == [str(i) for i in range(8)]


def test_a_restricted_job_stays_on_its_gpus() -> None:
    assert [e["CUDA_VISIBLE_DEVICES"] for e in gpu_worker_env(2, "3, 5")] == ["3", "5"]
    assert gpu_worker_env(1, "GPU-6f2a") == [{"CUDA_VISIBLE_DEVICES": "GPU-6f2a"}]
    assert [e["CUDA_VISIBLE_DEVICES"] for e in gpu_worker_env(2, "")] == ["0", "1"]
    with pytest.raises(ValueError, match="names 1"):
        gpu_worker_env(2, "4")


def test_only_auto_and_cuda_spread_over_gpus() -> None:
    assert local_gpus("cpu") == 0
    assert local_gpus("cuda:1") == 0
    assert local_gpus(None) == 0


def _visible() -> str | None:
    return os.environ.get("CUDA_VISIBLE_DEVICES")


def test_each_worker_process_sees_only_its_gpu() -> None:
    # No GPU is needed to check the pinning itself: the variable is what CUDA reads.
    envs = gpu_worker_env(2, "7,9")
    with pinned_cluster(envs, 1) as cluster, Client(cluster) as client:
        seen = client.run(_visible)
    assert sorted(seen.values()) == ["7", "9"]


def test_two_local_clusters_at_once_do_not_warn_about_a_port():
    import warnings

    from pipeline.cluster import ClusterSpec, dask_client

    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        with dask_client(ClusterSpec(workers=1)) as a, dask_client(ClusterSpec(workers=1)) as b:
            assert a.submit(sum, [1, 2]).result() == b.submit(sum, [3]).result() == 3
    assert not [w for w in seen if "already in use" in str(w.message)]
