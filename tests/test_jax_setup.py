"""The one JAX set-up (issue 15/16): jaxnav's XLA:CPU flags and who wins when they clash."""

from __future__ import annotations

import os

from jaxnav.jax_setup import CPU_FLAGS, claim_core, set_cpu_flags, worker_cores


def _named(flags: str) -> dict[str, str]:
    return dict(f.lstrip("-").split("=", 1) for f in flags.split())


def test_cpu_flags_are_added_once_and_the_users_choice_wins(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_use_xnnpack=true --xla_force_host_platform_device_count=2")
    first = set_cpu_flags()
    named = _named(first)
    assert named["xla_cpu_use_xnnpack"] == "true"  # named by the user: left alone
    assert named["xla_force_host_platform_device_count"] == "2"
    for k, v in CPU_FLAGS.items():
        if k != "xla_cpu_use_xnnpack":
            assert named[k] == v
    assert set_cpu_flags() == first  # idempotent: nothing named twice
    assert len(first.split()) == len(named)
    monkeypatch.delenv("XLA_FLAGS")
    assert _named(set_cpu_flags()) == CPU_FLAGS


def test_the_tests_run_under_jaxnavs_flags():
    """conftest.py's configure_jax set every flag of CPU_FLAGS (or CI named it)."""
    assert set(CPU_FLAGS) <= set(_named(os.environ.get("XLA_FLAGS", "")))


def test_worker_cores_one_core_each_or_none(monkeypatch):
    monkeypatch.delenv("JAXNAV_PIN_WORKERS", raising=False)
    if not hasattr(os, "sched_getaffinity"):
        assert worker_cores(1) is None
        return
    cores = sorted(os.sched_getaffinity(0))
    assert worker_cores(len(cores)) == cores
    assert worker_cores(1) == cores[:1]
    assert worker_cores(len(cores) + 1) is None  # too few cores: nobody is pinned
    assert worker_cores(0) is None
    monkeypatch.setenv("JAXNAV_PIN_WORKERS", "0")
    assert worker_cores(1) is None


def _affinity_after_a_pause() -> set[int]:
    """A worker's CPU set, after a pause long enough that the other worker takes the next task."""
    import time

    time.sleep(0.5)
    return os.sched_getaffinity(0)


def test_pool_workers_pin_themselves_to_distinct_cores(monkeypatch):
    """The one process pool (:class:`jaxnav.batch.WorkerPool`, also the Monte Carlo's) pins
    each spawned worker to its own core, in turn; with no cores to give, nobody is pinned."""
    import multiprocessing as mp

    from jaxnav.batch import WorkerPool

    monkeypatch.delenv("JAXNAV_PIN_WORKERS", raising=False)
    cores = worker_cores(2)
    if cores is None:
        return  # a platform that cannot pin, or fewer than 2 cores: worker_cores says so (tested above)
    with WorkerPool(2) as pool:
        pool.submit(os.getpid).result()  # both workers up
        seen = [f.result() for f in [pool.submit(_affinity_after_a_pause) for _ in range(2)]]
    assert all(len(s) == 1 for s in seen) and seen[0] != seen[1] and set().union(*seen) == set(cores), seen
    counter = mp.get_context("spawn").Value("i", 0)
    assert claim_core(counter, None) is None and counter.value == 0  # no cores: no claim


def test_trim_cache_keeps_the_most_recently_used_entries_and_runs_once_per_interval(tmp_path):
    """jaxnav's own size limit on the compilation cache (JAX's is off: it scans the whole
    folder on every write): the least recently used entries go first, each with its ``-atime``
    stamp; within the interval a second trim does nothing."""
    import time

    from jaxnav.jax_setup import trim_cache

    now = time.time()
    for i in range(5):
        p = tmp_path / f"jit_f-{i:064x}-cache"
        p.write_bytes(b"x" * 100)
        os.utime(p, (now - 1000 + i, now - 1000 + i))
        (tmp_path / f"jit_f-{i:064x}-atime").write_bytes(int((now - 1000 + i) * 1e9).to_bytes(8, "little"))
    # entry 0 was read recently (JAX's access stamp, from when its own limit was on): kept
    (tmp_path / f"jit_f-{0:064x}-atime").write_bytes(int(now * 1e9).to_bytes(8, "little"))
    assert trim_cache(tmp_path, 250) == 300
    kept = sorted(int(p.name.split("-")[1], 16) for p in tmp_path.glob("*-cache"))
    assert kept == [0, 4]
    assert sorted(int(p.name.split("-")[1], 16) for p in tmp_path.glob("*-atime")) == [0, 4]
    (tmp_path / f"jit_g-{9:064x}-cache").write_bytes(b"y" * 1000)
    assert trim_cache(tmp_path, 250) == 0  # trimmed less than an interval ago: skipped
    assert trim_cache(tmp_path, 250, interval_s=0.0) > 0
