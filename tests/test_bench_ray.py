"""Benchmark sweeps on Ray: the records of a serial run, from 2 local Ray workers, a killed
worker's run retried, and one error line for an address nothing answers on."""

from __future__ import annotations

import json
import os
import signal
import time

import pytest

from octopilot.bench.runner import read_results, run_bench
from octopilot.bench.suite import load_suite

ray = pytest.importorskip("ray", reason="the cluster extra (ray) is not installed")

from test_bench import cli, tiny  # noqa: E402,F401 - the same tiny study and its fixture

#: what may differ between two runs of the same study
TIMING = {"time_s", "timestamp"}


def _by_key(path) -> dict:
    return {(r["scenario"], r["planner"], r["run"]): {k: v for k, v in r.items()
                                                     if k not in TIMING}
            for r in read_results(path)}


@pytest.fixture(scope="module")
def ray_local():
    """One local Ray instance for the module (starting one costs about 5 s)."""
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             configure_logging=False)
    yield
    ray.shutdown()


def test_two_ray_workers_write_the_records_a_serial_run_writes(tiny, ray_local):  # noqa: F811
    suite = load_suite(tiny / "tiny.toml")
    serial = run_bench(suite, tiny / "serial", seed=5, progress=False)
    on_ray = run_bench(suite, tiny / "ray", seed=5, jobs=2, ray=True, progress=False)
    assert serial.completed == on_ray.completed == 4
    assert on_ray.engine == {"name": "ray", "workers": 2, "address": "local"}
    assert _by_key(on_ray.results) == _by_key(serial.results)  # every field but the timings
    sj = json.loads((tiny / "ray" / "suite.json").read_text())
    assert sj["engines"] == [{"name": "ray", "workers": 2, "address": "local"}]

    from octopilot.bench.report import write_report

    pytest.importorskip("matplotlib")
    text = write_report(tiny / "ray").read_text()
    assert "Run by Ray on 2 workers (a local instance)." in text


def test_a_killed_worker_loses_only_its_run_which_is_retried(tiny, ray_local):  # noqa: F811
    from octopilot.bench import ray_engine

    killed: list[int] = []
    real_new_actor = ray_engine.RayPool.new_actor

    def new_actor(self):
        actor = real_new_actor(self)
        if not killed:  # the first worker dies (SIGKILL) before its run comes back
            pid = ray.get(actor.pid.remote())
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)
            for _ in range(100):
                try:
                    os.kill(pid, 0)
                except ProcessLookupError:
                    break
                time.sleep(0.05)
        return actor

    suite = load_suite(tiny / "tiny.toml")
    serial = run_bench(suite, tiny / "serial", seed=5, progress=False)
    pool_sizes = []
    real_close = ray_engine.RayPool.close

    def close(self):
        pool_sizes.append(len(self.actors))
        real_close(self)

    mp = pytest.MonkeyPatch()
    mp.setattr(ray_engine.RayPool, "new_actor", new_actor)
    mp.setattr(ray_engine.RayPool, "close", close)
    try:
        res = run_bench(suite, tiny / "ray", seed=5, jobs=2, ray=True, progress=False)
    finally:
        mp.undo()
    assert killed and res.completed == 4
    assert pool_sizes == [3]  # the dead worker's run went to a third one
    lines = (tiny / "ray" / "results.jsonl").read_text().splitlines()
    assert len(lines) == 4  # each run once: nothing lost, nothing twice
    assert _by_key(res.results) == _by_key(serial.results)


def test_an_address_nothing_answers_on_is_one_line(tiny):  # noqa: F811
    r = cli("bench", "tiny.toml", "-o", "out", "--ray", "127.0.0.1:9", "-q", cwd=tiny)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("octopilot: error: --ray 127.0.0.1:9: "
                                                   "cannot reach a Ray cluster there"), r.stderr
    assert not (tiny / "out" / "results.jsonl").exists()


def test_resume_on_ray_runs_only_what_is_missing(tiny, ray_local):  # noqa: F811
    suite = load_suite(tiny / "tiny.toml")
    serial = run_bench(suite, tiny / "serial", seed=5, progress=False)
    results = tiny / "serial" / "results.jsonl"
    full = _by_key(results)
    lines = results.read_text().splitlines(keepends=True)
    results.write_text("".join(lines[:2]) + lines[2][:17])  # two runs and a half-written one
    res = run_bench(suite, tiny / "serial", seed=5, jobs=2, ray=True, resume=True,
                    progress=False)
    assert (res.skipped, res.completed) == (2, 2) and serial.completed == 4
    assert _by_key(results) == full
    sj = json.loads((tiny / "serial" / "suite.json").read_text())
    assert [e["name"] for e in sj["engines"]] == ["serial", "ray"]
