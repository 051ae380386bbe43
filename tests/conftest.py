"""Shared fixtures. Threads and seeds are fixed so tests behave the same on 2 cores and on CI."""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import pytest
import torch

torch.set_num_threads(1)
torch.manual_seed(0)
random.seed(0)
np.random.seed(0)

DATA = Path(__file__).resolve().parent.parent.parent / "shared" / "data"
POSEGRAPHS = DATA / "posegraphs"


def data_file(rel: str) -> Path:
    """A file from ../shared/data; the test is skipped (with the reason) where the folder is absent."""
    path = DATA / rel
    if not path.is_file():
        pytest.skip(f"{path} not present (real data lives in ../shared/data)")
    return path


@pytest.fixture
def cfg():
    from msn_backend.config import load_config

    c = load_config()
    c.refinement.min_interval_s = 0.0
    return c


# -- real backend processes on loopback ------------------------------------------------------------------

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture
def backend_process(tmp_path):
    """Factory for backend processes; every one it made is stopped at teardown, also on failure."""
    from msn_backend.launch import BackendProcess, free_port

    made: list[BackendProcess] = []

    def make(run_dir: Path | None = None, **kw) -> BackendProcess:
        p = BackendProcess(run_dir or tmp_path / "run", kw.pop("port", None) or free_port(), **kw)
        made.append(p)
        return p.start()

    yield make
    for p in made:
        p.stop()
