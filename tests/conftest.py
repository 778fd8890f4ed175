"""Shared fixtures and helpers: sessions on the mock rig written into a temporary folder, and
the errors of a tree that must not load."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from moecare_tasks.errors import InputError, InputErrors
from moecare_tasks.runner import Session
from moecare_tasks.tree_language import load_tree

REPO = Path(__file__).resolve().parent.parent
MOCK_CONFIG = REPO / "configs" / "mock.yaml"


def all_errors(error: InputError) -> list[InputError]:
    """The errors an InputError carries (several, for InputErrors)."""
    return error.errors if isinstance(error, InputErrors) else [error]


def load_error(path: Path, overrides: dict[str, str] | None = None) -> list[InputError]:
    """Every error loading the tree at `path` raises (the test fails if it loads)."""
    with pytest.raises(InputError) as info:
        load_tree(path, overrides)
    return all_errors(info.value)


def interrupt_at_line(n: int):
    """A progress callback that presses Ctrl-C (raises KeyboardInterrupt) at its n-th line;
    the runner prints a line as each probe begins."""
    lines: list[str] = []

    def show(line: str) -> None:
        lines.append(line)
        if len(lines) == n:
            raise KeyboardInterrupt

    return show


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
