"""Shared fixtures: sessions on the mock rig, written into a temporary folder."""

from __future__ import annotations

from pathlib import Path

import pytest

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
