"""The edge budget changes how windows are batched, not what the cache holds."""

from __future__ import annotations

import numpy as np
import zarr
from cache_testing import cache_args

from pipeline.cli import main


def test_two_budgets_give_the_same_cache(workdir, base_ckpt, shards, store32, scheduler) -> None:
    # One window per forward against the default budget, which batches many.
    out = workdir / "cache32-one-window"
    assert main(cache_args(out, base_ckpt, shards, "--dtype", "float32", "--batch-edges", "1",
                           "--scheduler", scheduler)) == 0
    one = zarr.open_group(str(out / "50_60" / "val.zarr"), mode="r")
    default = zarr.open_group(str(store32), mode="r")
    a, b = one.attrs.asdict(), default.attrs.asdict()
    assert a["batch_edges"] == 1 and b["batch_edges"] > 1
    assert {k: v for k, v in a.items() if k != "batch_edges"} == {
        k: v for k, v in b.items() if k != "batch_edges"}
    parts = sorted(default["parts"].group_keys())
    assert parts == sorted(one["parts"].group_keys()) and parts
    for part in parts:
        for key in sorted(default["parts"][part].array_keys()):
            x, y = one["parts"][part][key][...], default["parts"][part][key][...]
            assert x.shape == y.shape and x.dtype == y.dtype, key
            if np.issubdtype(x.dtype, np.floating):
                # float32 sums in another order: up to 2.3e-5 apart on the mode queries here.
                np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-4, err_msg=key)
            else:
                np.testing.assert_array_equal(x, y, err_msg=key)
