"""Shared fixtures: sessions on the mock rig, written into a temporary folder."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from moecare_tasks.runner import Session

REPO = Path(__file__).resolve().parent.parent
MOCK_CONFIG = REPO / "configs" / "mock.yaml"


@pytest.fixture
def mock_session(tmp_path):
    """Factory: a prepared Session of a tree on the mock rig (progress silenced)."""
    sessions = []

    def make(tree: str = "haircare", *assignments: str, progress=None) -> Session:
        session = Session(
            tree, MOCK_CONFIG, list(assignments), tmp_path / f"run{len(sessions)}", progress
        )
        sessions.append(session)
        return session

    return make


@pytest.fixture(scope="module")
def one_torch_thread():
    """Small matrices: one torch thread is faster and steadier on a shared 2-core machine."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
