"""Tests of ``model.mmtrans`` (a package, so its module names do not clash with tests/model)."""
