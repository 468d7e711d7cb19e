"""Missing shared fixtures: one skip reason per test, one summary line for the suite."""

from __future__ import annotations

import pytest
import shared_fixtures


def test_missing_fixtures_are_named_once(tmp_path, monkeypatch):
    monkeypatch.setattr(shared_fixtures, "SHARED", tmp_path / "shared")
    assert shared_fixtures.missing() == ["av2-fixtures", "qcnet-parity"]
    with pytest.raises(pytest.skip.Exception, match="shared fixture missing: ../shared/av2"):
        shared_fixtures.require("av2-fixtures")
    line = shared_fixtures.summary_line(shared_fixtures.missing(), 12)
    assert "\n" not in line and line.startswith("12 tests skipped")
    assert "av2-fixtures/" in line and "qcnet-parity/" in line and str(tmp_path) in line
    (tmp_path / "shared" / "av2-fixtures").mkdir(parents=True)
    assert shared_fixtures.require("av2-fixtures") == tmp_path / "shared" / "av2-fixtures"
    assert shared_fixtures.missing() == ["qcnet-parity"]
