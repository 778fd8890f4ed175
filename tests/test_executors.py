"""Shard executors: the same shards inline, in a local pool and on a local Ray; resumption after
a killed run; progress; the backend's errors."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from moecare_tasks import cli
from moecare_tasks.sim import executors
from moecare_tasks.sim.dataset import generate_dataset, shard_path
from moecare_tasks.sim.executors import (
    BackendUnavailable,
    InlineExecutor,
    PoolExecutor,
    ProgressMeter,
    make_executor,
)
from tests.test_sim_dataset import SMALL


def _contents(folder: Path) -> dict[str, bytes]:
    """Every array of every shard in `folder`, as bytes (the zip's timestamps aside)."""
    out = {}
    for path in sorted(folder.glob("shard_*.npz")):
        with np.load(path) as data:
            for key in data.files:
                array = data[key]
                out[f"{path.name}/{key}"] = array.dtype.str.encode() + array.tobytes()
    return out


def _job(task: int, tick) -> tuple[int, int]:
    """A shard job: ticks once per unit, returns (task, its square)."""
    for _ in range(task):
        tick(1)
    return task, task * task


def test_pool_and_inline_run_every_job_and_pass_its_ticks():
    # Thousands of ticks: a worker's queue thread is still sending some when its result is back.
    tasks = [3000, 1, 4000, 1, 5000]
    for executor in (InlineExecutor(), PoolExecutor(2, start_method="fork")):
        ticks = []
        with executor:
            results = sorted(executor.map_unordered(_job, tasks, ticks.append))
        assert results == sorted((t, t * t) for t in tasks)
        assert sum(ticks) == sum(tasks)


def test_shards_are_the_same_inline_and_in_a_pool(tmp_path):
    generate_dataset(6, tmp_path / "one", seed=4, shard_size=2, params=SMALL)
    generate_dataset(6, tmp_path / "two", seed=4, shard_size=2, params=SMALL, workers=2)
    one, two = _contents(tmp_path / "one"), _contents(tmp_path / "two")
    assert len(one) > 3 * 20 and one == two


def test_shards_are_the_same_on_a_local_ray_on_loopback(tmp_path):
    ray = pytest.importorskip("ray")
    generate_dataset(6, tmp_path / "pool", seed=4, shard_size=2, params=SMALL, workers=2)
    lines: list[str] = []
    with executors.RayExecutor(2):  # generate_dataset's own start-up, made here to look at it
        assert ray._private.worker.global_worker.node.node_ip_address == "127.0.0.1"
        assert ray.cluster_resources()["CPU"] == 2
        report = generate_dataset(
            6,
            tmp_path / "ray",
            seed=4,
            shard_size=2,
            params=SMALL,
            workers=2,
            backend="ray",
            progress=lines.append,
        )
    assert not ray.is_initialized()  # shut down after the run
    assert report.shards_written == 3 and "local Ray with 2 CPUs" in lines[0]
    assert lines[-1].startswith("dataset: 6/6 samples")
    assert _contents(tmp_path / "ray") == _contents(tmp_path / "pool")


_KILLED_RUN = """
import sys
from pathlib import Path
from moecare_tasks.sim.dataset import generate_dataset
from tests.test_sim_dataset import SMALL
generate_dataset(12, Path(sys.argv[1]), seed=2, shard_size=2, params=SMALL, workers=2)
"""


def test_a_killed_run_resumes_to_the_same_shards(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    run = subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(_KILLED_RUN), str(tmp_path / "killed")],
        env=env,
        start_new_session=True,
    )
    deadline = time.monotonic() + 120
    # Killed once any shard is written (under load the pool need not finish shard 0 first).
    while not list((tmp_path / "killed").glob("shard_*.npz")) and time.monotonic() < deadline:
        assert run.poll() is None, "the run ended before it could be killed"
        time.sleep(0.05)
    os.killpg(run.pid, signal.SIGKILL)  # the driver and its pool, mid-run
    run.wait()
    assert not (tmp_path / "killed" / "manifest.json").exists()
    before = len(list((tmp_path / "killed").glob("shard_*.npz")))
    assert 1 <= before < 6
    report = generate_dataset(12, tmp_path / "killed", seed=2, shard_size=2, params=SMALL)
    assert report.shards_kept == before and report.shards_written == 6 - before
    assert not list((tmp_path / "killed").glob(".*tmp"))
    generate_dataset(12, tmp_path / "whole", seed=2, shard_size=2, params=SMALL)
    assert _contents(tmp_path / "killed") == _contents(tmp_path / "whole")


def test_a_partial_set_is_completed(tmp_path):
    generate_dataset(6, tmp_path / "whole", seed=7, shard_size=2, params=SMALL)
    partial = tmp_path / "partial"
    generate_dataset(6, partial, seed=7, shard_size=2, params=SMALL)
    shard_path(partial, 0).unlink()
    shard_path(partial, 2).write_bytes(shard_path(partial, 2).read_bytes()[:100])  # torn write
    report = generate_dataset(6, partial, seed=7, shard_size=2, params=SMALL)
    assert report.shards_kept == 1 and report.shards_written == 2
    assert _contents(partial) == _contents(tmp_path / "whole")


def test_progress_is_plain_lines_off_a_terminal():
    lines: list[str] = []
    meter = ProgressMeter(10, "samples", "dataset", lines.append, bar=None, every_s=0.0)
    meter.update(4)
    meter.update(20)  # a retried job's units again: capped at the total
    meter.close()  # the last line is said once
    assert meter.done == 10 and len(lines) == 2
    assert lines[0].startswith("dataset: 4/10 samples") and lines[1].startswith("dataset: 10/10")


def test_backend_errors_name_the_fix(monkeypatch, tmp_path, capsys):
    with pytest.raises(ValueError, match="valid: local, ray"):
        make_executor("dask")
    with pytest.raises(ValueError, match="--address needs --backend ray"):
        make_executor("local", 2, "127.0.0.1:6379")
    monkeypatch.setattr(executors, "ray_installed", lambda: False)
    with pytest.raises(BackendUnavailable, match=r"moecare-tasks\[cluster\]"):
        make_executor("ray", 2)
    code = cli.main(
        ["sim", "dataset", "--n", "2", "--out", str(tmp_path / "d"), "--backend", "ray"]
    )
    assert code == 2 and "moecare-tasks[cluster]" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()


def _arap_contents(folder: Path) -> dict[str, bytes]:
    out = {}
    for path in sorted(folder.glob("arap_*.npz")):
        with np.load(path) as data:
            for key in data.files:
                out[f"{path.name}/{key}"] = data[key].tobytes()
    return out


@pytest.fixture(scope="module")
def small_set(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("small") / "data"
    generate_dataset(6, folder, seed=4, shard_size=2, params=SMALL)
    return folder


def _arap_copy(small_set: Path, folder: Path) -> Path:
    folder.mkdir()
    for path in small_set.iterdir():
        (folder / path.name).write_bytes(path.read_bytes())
    return folder


def test_arap_inputs_are_the_same_inline_and_in_a_pool(small_set, tmp_path):
    from moecare_tasks.training.contact import prepare_arap_inputs

    lines: list[str] = []
    one = _arap_copy(small_set, tmp_path / "one")
    two = _arap_copy(small_set, tmp_path / "two")
    assert len(prepare_arap_inputs(one, progress=lines.append)) == 3
    prepare_arap_inputs(two, workers=2)
    assert "3 of 3 shards to fit, 1 worker (inline)" in lines[0]
    assert lines[-1].startswith("ARAP inputs: 6/6 fits")
    assert _arap_contents(one) == _arap_contents(two) and len(_arap_contents(one)) == 9
    lines.clear()
    prepare_arap_inputs(one, progress=lines.append)  # all cached: nothing to do
    assert lines == []


@pytest.mark.slow
def test_arap_inputs_are_the_same_on_a_local_ray(small_set, tmp_path):
    pytest.importorskip("ray")
    from moecare_tasks.training.contact import prepare_arap_inputs

    local = _arap_copy(small_set, tmp_path / "local")
    on_ray = _arap_copy(small_set, tmp_path / "ray")
    prepare_arap_inputs(local)
    prepare_arap_inputs(on_ray, workers=2, backend="ray")
    assert _arap_contents(on_ray) == _arap_contents(local)
