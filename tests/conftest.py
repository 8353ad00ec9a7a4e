"""Shared fixtures. Real-data tests read ``../shared`` through ``MAQP_SHARED`` and skip, saying why, without it."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

torch.set_num_threads(min(2, os.cpu_count() or 1))


@pytest.fixture(autouse=True, scope="session")
def _cache_dir(tmp_path_factory) -> None:
    """The execution-choice cache (``maqp run --precision auto``) of a test session lives in a temporary folder,
    never in the user's ``~/.cache/maqp``."""
    if "MAQP_CACHE_DIR" not in os.environ:
        os.environ["MAQP_CACHE_DIR"] = str(tmp_path_factory.mktemp("maqp_cache"))


def _shared_root() -> Path | None:
    env = os.environ.get("MAQP_SHARED")
    if not env:
        return None
    p = Path(env)
    return p if p.is_dir() else None


@pytest.fixture(scope="session")
def shared() -> Path:
    """Root of the read-only reference material (``../shared``); skips when MAQP_SHARED is unset or missing."""
    root = _shared_root()
    if root is None:
        pytest.skip("real-data test: set MAQP_SHARED to the shared/ folder (CI sets it to ../shared)")
    return root


@pytest.fixture(scope="session")
def shared_weights(shared: Path) -> Path:
    return shared / "weights"


@pytest.fixture(scope="session")
def cornell_root(shared: Path) -> Path:
    return shared / "data" / "cornell"
