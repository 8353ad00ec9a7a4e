"""Shared fixtures. Real-data tests read ``../shared`` through ``MAQP_SHARED`` and skip, saying why, without it."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

torch.set_num_threads(min(2, os.cpu_count() or 1))

#: the tests measured over ~5 s (tests/slow_tests.txt, one node id per line; an id without ``[...]`` covers every
#: parametrisation): marked ``slow`` here, so ``pytest -m "not slow"`` (``make test-fast``) leaves them out
_SLOW_LIST = Path(__file__).with_name("slow_tests.txt")


def _slow_ids() -> set[str]:
    if not _SLOW_LIST.is_file():
        return set()
    lines = (ln.split("#", 1)[0].strip() for ln in _SLOW_LIST.read_text(encoding="utf-8").splitlines())
    return {ln for ln in lines if ln}


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    slow = _slow_ids()
    if not slow:
        return
    for item in items:
        nodeid = item.nodeid.replace("\\", "/")
        if nodeid in slow or nodeid.split("[", 1)[0] in slow:
            item.add_marker(pytest.mark.slow)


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
