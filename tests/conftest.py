"""Shared fixtures. The test command sets CSNAP_FAST=1; tests that write data use a temporary data root."""

import os

import numpy as np
import pytest

os.environ.setdefault("CSNAP_FAST", "1")
os.environ.setdefault("MPLBACKEND", "Agg")
# the same arithmetic on every CPU (auto would be bf16 with AMX); test_quantize tests the other paths
os.environ.setdefault("CSNAP_PRECISION", "fp32")


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


@pytest.fixture
def tmp_data_root(tmp_path, monkeypatch):
    """Point csnap_lib.paths at an empty temporary data root for the duration of a test."""
    monkeypatch.setenv("CSNAP_DATA", str(tmp_path / "data"))
    return tmp_path / "data"


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    """One temporary data root for a whole test module (its scenes and tiny auto-encoder are made once)."""
    root = tmp_path_factory.mktemp("data")
    old = os.environ.get("CSNAP_DATA")
    os.environ["CSNAP_DATA"] = str(root)
    yield root
    if old is None:
        os.environ.pop("CSNAP_DATA", None)
    else:
        os.environ["CSNAP_DATA"] = old
