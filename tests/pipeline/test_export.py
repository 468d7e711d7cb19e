"""``tempens base-outputs`` on the real fixtures reproduces the reference's parity files."""

import numpy as np
import pytest
from av2_testing import FIXTURES, REPO

from model.errors import InputError
from pipeline.cli import main
from pipeline.export import OUTPUT_KEYS

PARITY = REPO / ".." / "shared" / "qcnet-parity"


def test_base_outputs_equal_the_reference(tmp_path):
    out = tmp_path / "outputs"
    assert main(["base-outputs", "--ckpt", str(PARITY / "qcnet_av2_random.ckpt"),
                 "--root", str(FIXTURES.parent), "--split", "val", "--out", str(out),
                 "--limit", "1"]) == 0
    [written] = sorted(out.glob("*.npz"))
    got, want = np.load(written), np.load(PARITY / f"expected_{written.stem}.npz")
    assert set(got.files) == set(want.files)
    np.testing.assert_array_equal(got["agent_id"], want["agent_id"])
    for key in OUTPUT_KEYS:
        np.testing.assert_allclose(got[key], want[key], atol=1e-4, rtol=1e-4, err_msg=key)


def test_base_outputs_refuses_a_40_70_checkpoint(tmp_path):
    from model.qcnet.checkpoint import save_base
    from model.qcnet.config import QCNetConfig
    from model.qcnet.network import QCNet
    from model.variant import V40_70

    ckpt = save_base(QCNet(QCNetConfig.for_variant(V40_70, "small")), tmp_path / "b.ckpt")
    with pytest.raises(InputError, match="50/60"):
        main(["base-outputs", "--ckpt", str(ckpt), "--root", str(FIXTURES.parent),
              "--out", str(tmp_path / "o")])
