"""jaxnav.batch: sharded batches, jax.distributed, padding, and the resumable batch command."""

from __future__ import annotations

import argparse
import json
import os
import pickle
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest

from jaxnav import batch, batch_manifest
from jaxnav.cli import batch as cli_batch
from jaxnav.episodes.load import PipelineError
from jaxnav.episodes.simulated import filter_noise, simulated_batch
from jaxnav.filter import run_filter
from jaxnav.sim import get_preset
from jaxnav.types import FilterConfig

# tiny shapes keep the compiles short; the epipolar filter uses the same update code
# (structured_update: eigh and cholesky) as the trifocal one and compiles in half the time
CFG = get_preset("paper-loop").replace(duration=4.0, max_features=16)
FCFG = FilterConfig(method="epipolar", iterations=1, updates="sequential")
ROOT = Path(__file__).resolve().parents[1]

PRELUDE = """
import os, sys, json, pickle
import numpy as np
import jax
jax.config.update("jax_enable_x64", True)
from jaxnav import batch
from jaxnav.filter import FilterConfig
FCFG = FilterConfig(method="epipolar", iterations=1, updates="sequential")
INPUTS, NOISE = pickle.loads(open(os.environ["JAXNAV_TEST_INPUTS"], "rb").read())
"""


def _env(devices: int, inputs: Path) -> dict:
    env = dict(os.environ)
    env["JAXNAV_TEST_INPUTS"] = str(inputs)
    env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices} --xla_cpu_multi_thread_eigen=false"
    env["OPENBLAS_NUM_THREADS"] = "1"
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env.pop("JAX_PLATFORMS", None)
    env["JAX_PLATFORMS"] = "cpu"
    return env


def _script(tmp_path: Path, name: str, body: str) -> Path:
    p = tmp_path / name
    p.write_text(PRELUDE + textwrap.dedent(body))
    return p


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory):
    """Eight runs of CFG, each filtered alone on one device with plain run_filter; the inputs
    are also pickled for the subprocesses (which then need not simulate)."""
    _, inputs, _ = simulated_batch(CFG, list(range(8)))
    noise = filter_noise(CFG)
    outs = [run_filter(jax.tree.map(lambda x: x[b], inputs), FCFG, noise) for b in range(8)]  # noqa: B023
    assert len(jax.devices()) == 1
    path = tmp_path_factory.mktemp("batch") / "inputs.pkl"
    path.write_bytes(pickle.dumps((jax.tree.map(np.asarray, inputs), jax.tree.map(np.asarray, noise))))
    return inputs, jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *outs), path


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_sharded_batch_matches_single_device_and_is_split(tmp_path: Path, reference) -> None:  # noqa: ANN001
    script = _script(
        tmp_path,
        "shard.py",
        """
        assert jax.device_count() == 4, jax.devices()
        out = batch.run_many(INPUTS, FCFG, NOISE)
        shards = out.P.addressable_shards
        np.savez(sys.argv[1], *[np.asarray(x) for x in jax.tree.leaves(out)])
        print(json.dumps({
            "devices": len(out.P.sharding.device_set),
            "shard_rows": sorted(int(s.data.shape[0]) for s in shards),
            "shard_devices": len({s.device for s in shards}),
            "shard_starts": sorted(int(s.index[0].start or 0) for s in shards),
        }))
    """,
    )
    dst = tmp_path / "shard.npz"
    cmd = [sys.executable, str(script), str(dst)]
    res = subprocess.run(cmd, env=_env(4, reference[2]), capture_output=True, text=True, timeout=240)
    assert res.returncode == 0, res.stderr[-3000:]
    r = json.loads(res.stdout.strip().splitlines()[-1])
    assert r["devices"] == 4
    assert r["shard_devices"] == 4 and r["shard_rows"] == [2, 2, 2, 2] and r["shard_starts"] == [0, 2, 4, 6]
    got = np.load(dst)
    leaves = jax.tree.leaves(reference[1])
    assert len(got.files) == len(leaves)
    for i, ref in enumerate(leaves):
        a = got[f"arr_{i}"]
        assert a.shape == ref.shape
        if a.dtype == bool:
            np.testing.assert_array_equal(a, ref)
        else:
            # two rows per device against eight on one: XLA compiles the two batch sizes into
            # different kernels, whose sums round differently (measured: 1.1e-12 relative,
            # positions); an error in the sharding would differ at the metre level
            np.testing.assert_allclose(a, ref, rtol=1e-10, atol=1e-12)


def test_two_process_distributed_matches_one_process(tmp_path: Path, reference) -> None:  # noqa: ANN001
    port = _free_port()
    script = _script(
        tmp_path,
        "dist.py",
        f"""
        pid = int(sys.argv[1])
        jax.distributed.initialize(f"127.0.0.1:{port}", num_processes=2, process_id=pid,
                                   initialization_timeout=120)
        assert jax.process_count() == 2 and jax.device_count() == 2 and jax.local_device_count() == 1
        mine = jax.tree.map(lambda x: x[2 * pid: 2 * pid + 2], INPUTS)  # this process's runs
        out = batch.run_many(mine, FCFG, NOISE, process_local=True)
        assert out.P.shape[0] == 4
        mine = batch.local_rows(out.nav.p)
        full = batch.to_host(out)
        if pid == 0:
            np.savez(sys.argv[2], p=full.nav.p, P=full.P, nis=full.nis, mine=mine)
        else:
            np.savez(sys.argv[2] + ".1.npz", mine=mine)
        jax.distributed.shutdown()
    """,
    )
    dst = tmp_path / "dist.npz"
    env = _env(1, reference[2])
    procs = [
        subprocess.Popen([sys.executable, str(script), str(i), str(dst)], env=env, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
        for i in range(2)
    ]  # fmt: skip
    try:
        outs = [p.communicate(timeout=240) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    for p, (_, err) in zip(procs, outs, strict=True):
        assert p.returncode == 0, err[-3000:]
    got = np.load(dst)
    reference = reference[1]
    assert got["p"].shape[0] == 4
    # the sharded lax.map program against plain run_filter: different kernels whose sums round
    # differently, as in the host-device test above (measured: 5.3e-13 relative, positions);
    # an error in the process split would differ at the metre level
    np.testing.assert_allclose(got["p"], reference.nav.p[:4], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(got["P"], reference.P[:4], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(got["nis"], reference.nis[:4], rtol=0, atol=1e-9)
    # each process holds its own rows of the global batch
    np.testing.assert_array_equal(got["mine"], got["p"][:2])
    np.testing.assert_array_equal(np.load(str(dst) + ".1.npz")["mine"], got["p"][2:])


def test_vmap_over_runs_takes_each_runs_own_branches(reference) -> None:  # noqa: ANN001
    """``strategy="vmap"`` and ``lax.map`` in chunks (``chunk=3``: 3, 3 and 2 runs vmapped):
    the leaves every run shares are passed once (``shared_leaves``),
    so the per-keyframe conds stay branches, and the update's consensus restarts and
    inflation run while any run of the batch needs them (``FilterConfig.batch_axis``), the
    others keeping their state.  Half the runs get 3x the pixel noise, so the runs take
    different branches; each run's output must equal the run alone."""
    inputs, _, _ = reference
    s = inputs.schedule
    extra = np.random.default_rng(0).normal(size=s.seq_uv.shape) * 3.0 * float(CFG.pixel_sigma)
    extra[4:] = 0.0
    inputs = inputs._replace(schedule=s._replace(seq_uv=s.seq_uv + extra * np.asarray(s.seq_mask)[..., None, None]))
    shared = dict(zip([jax.tree_util.keystr(k) for k, _ in jax.tree_util.tree_leaves_with_path(inputs)],
                      batch.shared_leaves(inputs), strict=True))  # fmt: skip
    assert shared[".schedule.seq_mask"] and shared[".schedule.do_seq"] and shared[".dts"]
    assert not shared[".schedule.seq_uv"] and not shared[".gyro"] and not shared[".nav0.p"]
    noise = filter_noise(CFG)
    alone = [run_filter(jax.tree.map(lambda x: x[b], inputs), FCFG, noise) for b in range(8)]  # noqa: B023
    no_consensus = [run_filter(jax.tree.map(lambda x: x[b], inputs), FCFG.replace(consensus=0), noise)  # noqa: B023
                    for b in range(8)]  # fmt: skip
    inflated = [bool(np.any(np.asarray(a.response) == 1)) for a in alone]
    dropped = [int(np.sum(a.used)) < int(np.sum(c.used)) for a, c in zip(alone, no_consensus, strict=True)]
    assert any(inflated) and not all(inflated) and any(dropped) and not all(dropped)  # the premise
    with pytest.raises(ValueError, match="batch_axis = 'runs', but run_filter is not called under jax.vmap"):
        run_filter(jax.tree.map(lambda x: x[0], inputs), FCFG.replace(batch_axis="runs"), noise)
    for out in (batch.run_many(inputs, FCFG, noise, strategy="vmap"),
                batch.run_many(inputs, FCFG, noise, chunk=3)):  # chunks of 3, 3 and 2 runs  # fmt: skip
        _equal_runs(out, alone)
    twice = jax.tree.map(lambda x: np.repeat(np.asarray(x)[:1], 2, axis=0), inputs)  # every leaf shared
    _equal_runs(batch.run_many(twice, FCFG, noise), alone[:1] * 2)


def _equal_runs(out, alone) -> None:  # noqa: ANN001
    """Each run ``b`` of the batch output ``out`` equals ``alone[b]``, run by itself."""
    for b, a in enumerate(alone):
        np.testing.assert_array_equal(np.asarray(out.feature_used)[b], np.asarray(a.feature_used))
        np.testing.assert_array_equal(np.asarray(out.response)[b], np.asarray(a.response))
        # a batch of 8 against one run: different kernels, sums rounded differently (measured
        # 2.4e-13 m); a run that took another run's restart would differ at the metre level
        for name in ("p", "v", "C", "ba", "bg"):
            np.testing.assert_allclose(np.asarray(getattr(out.nav, name))[b], np.asarray(getattr(a.nav, name)),
                                       rtol=1e-10, atol=1e-12)  # fmt: skip
        np.testing.assert_allclose(np.asarray(out.P)[b], np.asarray(a.P), rtol=1e-10, atol=1e-15)


def test_default_strategy_maps_on_cpu_and_vmaps_on_accelerators() -> None:
    class Gpu:
        platform = "gpu"

    assert jax.devices()[0].platform == "cpu" and batch.default_strategy() == "map"
    assert batch.default_strategy([Gpu()]) == "vmap"
    assert batch.default_strategy([jax.devices()[0], Gpu()]) == "vmap"


@pytest.mark.parametrize("strategy", ["map", "vmap"])
def test_padded_sequences_match_each_run_alone(strategy: str) -> None:
    """Padded keyframes run no update; under ``vmap`` their flags differ between the runs
    (batched), so the update runs as a branch where any run has one."""
    # K 9 / 13 keyframes, L 100 / 50 IMU steps per interval
    entries = [{"name": "a", "preset": "paper-loop", "seed": 5, "duration": 4.0, "sim": {"max_features": 16}},
               {"name": "b", "preset": "paper-loop", "seed": 6, "duration": 3.0,
                "sim": {"max_features": 16, "keyframe_every": 5}}]  # fmt: skip
    seqs, noise = [batch_manifest.load_sequence(e).inputs for e in entries], filter_noise(CFG)
    stacked, mask = batch.pad_sequences(seqs)
    K = [s.schedule.do_seq.shape[0] for s in seqs]
    assert mask.shape == (2, max(K)) and mask.sum(axis=1).tolist() == K
    for leaf in jax.tree.leaves(stacked):
        if np.issubdtype(np.asarray(leaf).dtype, np.floating):
            assert np.all(np.isfinite(np.asarray(leaf)))  # padded, never NaN
    out = batch.run_many(stacked, FCFG, noise, strategy=strategy)
    for b, s in enumerate(seqs):
        alone = run_filter(s, FCFG, noise)
        k = K[b]
        assert int(np.asarray(alone.used)[:, 0].sum()) > 0  # the updates really ran
        for name in ("p", "v", "C", "ba", "bg"):
            np.testing.assert_allclose(np.asarray(getattr(out.nav, name))[b, :k], np.asarray(getattr(alone.nav, name)),
                                       rtol=0, atol=1e-10)  # fmt: skip
        np.testing.assert_allclose(np.asarray(out.P)[b, :k], np.asarray(alone.P), rtol=0, atol=1e-10)
        np.testing.assert_allclose(np.asarray(out.nis)[b, :k], np.asarray(alone.nis), rtol=0, atol=1e-8)


def _entries(n: int) -> list[dict]:
    common = {"preset": "paper-loop", "duration": 4.0, "method": "epipolar", "updates": "sequential"}
    return [{"name": f"pl-{s}", "seed": s, **common, "sim": {"max_features": 16}, "filter": {"iterations": 1}}
            for s in range(n)]  # fmt: skip


def test_batch_command_resumes_without_redoing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[str] = []
    real = batch_manifest._default_runner

    class Interrupted(Exception):
        pass

    def interrupted(seqs):  # noqa: ANN001, ANN202
        if calls:
            raise Interrupted
        calls.extend(s.name for s in seqs)
        return real(seqs)

    out = tmp_path / "out"
    with pytest.raises(Interrupted):
        batch_manifest.run_manifest(_entries(3), out, batch_size=1, runner=interrupted, progress=None)
    assert calls == ["pl-0"]
    rep0 = json.loads((out / "sequences" / "pl-0.json").read_text())
    assert rep0["complete"] and rep0["ate_rmse_m"] > 0
    assert not (out / "sequences" / "pl-1.json").exists()
    assert not list((out / "sequences").glob(".*tmp"))  # atomic writes leave no temporaries

    manifest = tmp_path / "manifest.json"
    manifest.write_text(json.dumps({"defaults": {"preset": "paper-loop"}, "sequences": _entries(3)}))
    calls.clear()

    def counting(seqs):  # noqa: ANN001, ANN202
        calls.extend(s.name for s in seqs)
        return real(seqs)

    monkeypatch.setattr(batch_manifest, "_default_runner", counting)
    args = argparse.Namespace(manifest=str(manifest), out=str(out), batch_size=2, devices=None, workers=0)
    assert cli_batch.cmd_batch(args) == 0
    assert sorted(calls) == ["pl-1", "pl-2"]  # pl-0 was not redone
    rows = list(__import__("csv").DictReader(open(out / "summary.csv")))
    assert [r["name"] for r in rows] == ["pl-0", "pl-1", "pl-2"]
    assert [r["status"] for r in rows] == ["skipped", "done", "done"]
    assert all(float(r["ate_rmse_m"]) > 0 for r in rows)
    md = (out / "summary.md").read_text()
    assert "| pl-2 |" in md and "ate_rmse_m" in md

    # a third call does nothing; a truncated report is redone
    calls.clear()
    assert cli_batch.cmd_batch(args) == 0
    assert calls == []
    (out / "sequences" / "pl-1.json").write_text('{"name": "pl-1", "comp')
    assert cli_batch.cmd_batch(args) == 0
    assert calls == ["pl-1"]


def test_manifest_real_data_hook_and_validation(tmp_path: Path, reference) -> None:  # noqa: ANN001
    with pytest.raises(batch_manifest.NotSupportedError, match="not supported yet"):
        batch_manifest.load_sequence({"name": "k00", "dataset": "kitti", "path": "/data/00"})
    with pytest.raises(PipelineError, match="/data/MH_01 does not exist"):  # a real entry reaches the reader
        batch_manifest.load_sequence({"name": "mh01", "dataset": "euroc", "path": "/data/MH_01"})
    with pytest.raises(ValueError, match="unknown keys"):
        batch_manifest.load_sequence({"name": "mh01", "dataset": "euroc", "path": "V1_01", "durtion": 5})
    d = tmp_path / "m"
    d.mkdir()
    (d / "a.json").write_text(json.dumps({"preset": "paper-loop", "seed": 1}))
    (d / "b.json").write_text(
        json.dumps([{"name": "x", "preset": "paper-loop"}, {"name": "y", "preset": "paper-loop"}])
    )
    assert [e["name"] for e in batch_manifest.read_manifest(d)] == ["a", "x", "y"]
    (d / "c.json").write_text(json.dumps({"name": "x", "preset": "paper-loop"}))
    with pytest.raises(ValueError, match="twice"):
        batch_manifest.read_manifest(d)
    with pytest.raises(ValueError, match="unknown keys"):
        batch_manifest.load_sequence({"name": "z", "preset": "paper-loop", "sede": 3})
    m = tmp_path / "bad.json"
    m.write_text(json.dumps([{"name": "e", "dataset": "kitti", "path": "x"}]))
    with pytest.raises(SystemExit, match="not supported yet"):
        args = argparse.Namespace(manifest=str(m), out=str(tmp_path / "o"), batch_size=None, devices=None)
        cli_batch.cmd_batch(args)
    with pytest.raises(ValueError, match="same leading batch axis"):
        batch.run_many(reference[0]._replace(P0=reference[0].P0[:1]), FCFG, filter_noise(CFG))


def test_batched_monte_carlo_matches_one_run_at_a_time() -> None:
    """The one Monte Carlo (issue 16): ``batched=True`` filters each chunk of seeds as one
    batch through ``run_many``; every statistic equals the one-run-at-a-time path's to
    rounding (the same programs per run, so differences are reassociation only)."""
    from jaxnav.monte_carlo import monte_carlo_filter

    kw = dict(methods=("ins", "epipolar"), modes=("sequential",), workers=1, chunk=2, independent_noise=True)
    one = monte_carlo_filter(CFG, [0, 1, 2], **kw)  # type: ignore[arg-type]
    bat = monte_carlo_filter(CFG, [0, 1, 2], batched=True, **kw)  # type: ignore[arg-type]
    for key, st in one.items():
        a, b = st.summary(), bat[key].summary()
        assert a["runs"] == b["runs"] == 3 and b["all_finite"]
        np.testing.assert_allclose(bat[key].err_sq, st.err_sq, rtol=1e-9, atol=1e-18)
        np.testing.assert_allclose(bat[key].nees, st.nees, rtol=1e-9)
        np.testing.assert_allclose(bat[key].final_pos, st.final_pos, rtol=1e-9)
        assert bat[key].updates == st.updates and bat[key].nis == pytest.approx(st.nis, rel=1e-9)
    assert one[("sequential", "epipolar")].updates > 0


def test_monte_carlo_configuration_order_changes_nothing() -> None:
    """Workers start at different configurations (``run_filter_seeds(start=...)``, so that
    each compiles its own share first): the statistics of every ``(mode, method)`` are the
    same whatever the order, INS only run once per seed and counted in every mode."""
    from jaxnav.monte_carlo import run_filter_seeds

    kw = dict(methods=("ins", "epipolar"), modes=("sequential", "loop"), independent_noise=True)
    first = run_filter_seeds(CFG, [0, 1], start=0, **kw)  # type: ignore[arg-type]
    later = run_filter_seeds(CFG, [0, 1], start=1, **kw)  # type: ignore[arg-type]  (loop mode first)
    assert list(first) == list(later) == [(m, meth) for m in kw["modes"] for meth in kw["methods"]]
    for key, st in first.items():
        assert st.runs == later[key].runs == 2, key
        np.testing.assert_array_equal(later[key].err_sq, st.err_sq, err_msg=str(key))
        np.testing.assert_array_equal(later[key].nees, st.nees, err_msg=str(key))
        assert later[key].updates == st.updates and later[key].nis == st.nis, key
    np.testing.assert_array_equal(first[("loop", "ins")].err_sq, first[("sequential", "ins")].err_sq)


def test_worker_pool_matches_single_runs(reference) -> None:  # noqa: ANN001
    inputs, ref, _ = reference
    with batch.WorkerPool(2) as pool:
        out = pool.run(jax.tree.map(lambda x: x[:2], inputs), FCFG, filter_noise(CFG))
    np.testing.assert_allclose(out.nav.p, ref.nav.p[:2], rtol=0, atol=1e-12)
    np.testing.assert_allclose(out.P, ref.P[:2], rtol=0, atol=1e-12)


def test_manifest_real_data_entries(tmp_path: Path) -> None:
    """Real-data manifest entries go through :func:`jaxnav.episodes.real.real_episode` (issue 16):
    6 s of the shared EuRoC V1_01 (real IMU and ground truth, synthetic features along it),
    trifocal, with ``"smooth": true``; the report holds the real keyframes, updates ran, and
    the filter ends below the ATE of INS only on the same episode; with ``"smooth_passes": 1``
    the smoother's entry ends on the filter's own last estimate (an RTS pass does); an entry
    the smoother cannot use (loop updates) or with a bad number of passes is refused naming it."""
    from jaxnav.episodes.real import real_episode

    from .conftest import require_data

    require_data()
    m = tmp_path / "real.json"
    entry = {"name": "v101", "dataset": "euroc", "path": "V1_01", "duration": 6, "smooth": True, "smooth_passes": 1}
    m.write_text(json.dumps([entry]))
    args = argparse.Namespace(manifest=str(m), out=str(tmp_path / "o"), batch_size=None, devices=None, workers=0)
    assert cli_batch.cmd_batch(args) == 0
    r = json.loads((tmp_path / "o" / "sequences" / "v101.json").read_text())
    assert r["complete"] and r["all_finite"] and r["keyframes"] >= 10 and r["updates"] >= 5
    assert r["trajectory"]["t_s"][-1] - r["trajectory"]["t_s"][0] == pytest.approx(6.0, abs=0.3)
    ep = real_episode("euroc", "V1_01", duration=6)
    assert ep.provenance["source"] == "real" and len(ep.kf_t) == r["keyframes"]
    ins = np.asarray(run_filter(ep.inputs, FilterConfig(method="ins"), ep.noise).nav.p)
    ate_ins = float(np.sqrt(np.mean(np.sum((ins - ep.truth_p) ** 2, axis=1)[ep.truth_valid])))
    assert r["ate_rmse_m"] < ate_ins, (r["ate_rmse_m"], ate_ins)
    sm = r["smoothed"]
    assert sm["final_position_error_m"] == pytest.approx(r["final_position_error_m"], rel=1e-9)
    assert sm["ate_rmse_m"] < ate_ins and len(sm["est_p_m"]) == r["keyframes"]
    assert [q["pass"] for q in sm["passes"]] == [1] and sm["passes"][0]["ate_rmse_m"] == pytest.approx(sm["ate_rmse_m"])
    from jaxnav.batch_manifest import load_sequence

    with pytest.raises(ValueError, match="entry 'lp': smooth: .*mode='clone'"):
        load_sequence({"name": "lp", "preset": "paper-loop", "filter": {"mode": "paper"}, "smooth": True})
    for bad in (0, True, "3"):
        with pytest.raises(ValueError, match="entry 'sp': smooth_passes must be an integer >= 1"):
            load_sequence({"name": "sp", "preset": "paper-loop", "smooth": True, "smooth_passes": bad})
