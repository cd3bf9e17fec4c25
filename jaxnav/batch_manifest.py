"""``jaxnav batch MANIFEST --out DIR``: every sequence of a manifest through
:func:`jaxnav.batch.run_many` (or a :class:`jaxnav.batch.WorkerPool`), one report per
sequence written atomically, resumable (the manifest format and the outputs are described in
:mod:`jaxnav.batch`).  Every entry becomes an :class:`~jaxnav.episodes.episode.Episode`: simulated
(``"preset"``) or real (``"dataset"``: ``jaxnav run``'s readers); other datasets are added
with :func:`register_dataset`."""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import re
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import jax
import numpy as np

from jaxnav.batch import WorkerPool, run_many, to_host
from jaxnav.episodes.episode import Episode
from jaxnav.reports import write_report, write_text_atomic
from jaxnav.types import FilterConfig, FilterInputs, FilterNoise, FilterOutput


class NotSupportedError(ValueError):
    """A manifest entry of a kind this version cannot run yet."""


@dataclass(frozen=True)
class LoadedSequence:
    """One manifest entry made ready to filter: the entry, its :class:`~jaxnav.episodes.episode.Episode`
    (inputs, noise, keyframe times and truth) and the filter ``config`` to run it with."""

    entry: dict
    episode: Episode
    config: FilterConfig

    @property
    def name(self) -> str:
        return str(self.entry["name"])

    @property
    def inputs(self) -> FilterInputs:
        return self.episode.inputs

    @property
    def noise(self) -> FilterNoise:
        return self.episode.noise

    @property
    def imu_steps(self) -> int:
        return self.episode.imu_steps

    def group_key(self) -> tuple:
        """Sequences with equal keys can be filtered in one batch (same program, same noise)."""
        shapes = tuple((tuple(x.shape), str(x.dtype)) for x in jax.tree.leaves(self.inputs))
        noise = tuple(np.asarray(x).tobytes() for x in jax.tree.leaves(self.noise))
        return (self.config, shapes, noise)


DatasetLoader = Callable[[dict], LoadedSequence]
_DATASETS: dict[str, DatasetLoader] = {}


def register_dataset(name: str, loader: DatasetLoader) -> None:
    """Register the loader of real-data manifest entries ``{"dataset": name, ...}``: it gets the
    entry (with ``name``) and returns a :class:`LoadedSequence` (inputs, truth, config, noise)."""
    _DATASETS[name] = loader


def _register_real_datasets() -> None:
    from jaxnav.choices import DATASETS

    for name in DATASETS:
        _DATASETS.setdefault(name, _real_sequence)


def registered_datasets() -> tuple[str, ...]:
    """The dataset names manifest entries may use: ``jaxnav run``'s readers and whatever
    :func:`register_dataset` added."""
    _register_real_datasets()
    return tuple(_DATASETS)


_SIM_KEYS = {"name", "preset", "seed", "duration", "method", "updates", "sim", "filter", "independent_noise", "noise",
             "smooth", "smooth_passes"}  # fmt: skip
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


def _sim_sequence(entry: dict) -> LoadedSequence:
    from jaxnav.episodes.simulated import simulated_episode
    from jaxnav.evaluate import filter_config
    from jaxnav.sim import get_preset

    extra = set(entry) - _SIM_KEYS
    if extra:
        raise ValueError(
            f"entry {entry['name']!r}: unknown keys {sorted(extra)}; simulated entries take {sorted(_SIM_KEYS)}"
        )
    cfg = get_preset(entry["preset"])
    changes = dict(entry.get("sim", {}))
    if "duration" in entry:
        changes["duration"] = float(entry["duration"])
    cfg = cfg.replace(**changes) if changes else cfg
    method, updates = entry.get("method", "trifocal"), entry.get("updates", "sequential")
    fcfg = _with_smoother(entry, filter_config(method, updates, **entry.get("filter", {})))
    indep = bool(entry.get("independent_noise", False))
    ep = simulated_episode(cfg, int(entry.get("seed", 0)), fcfg.updates, independent_noise=indep, name=entry["name"])
    if "noise" in entry:  # the filter's noise from a noise file (the simulation keeps its own)
        from dataclasses import replace

        model = _noise_model(entry)
        ep = replace(ep, noise=model.filter_noise("synthetic"),
                     provenance={**ep.provenance, "noise": model.report()})  # fmt: skip
    return LoadedSequence(entry, ep, fcfg)


def _with_smoother(entry: dict, cfg: FilterConfig) -> FilterConfig:
    """``"smooth": true``: the filter also keeps the smoother's tape (:mod:`jaxnav.smooth`),
    refused for a configuration the smoother cannot use, naming the entry; ``"smooth_passes"``:
    the iterated smoother's passes (an integer ≥ 1)."""
    passes = entry.get("smooth_passes")
    if passes is not None and (not isinstance(passes, int) or isinstance(passes, bool) or passes < 1):
        raise ValueError(f"entry {entry['name']!r}: smooth_passes must be an integer >= 1, got {passes!r}")
    if not entry.get("smooth", False):
        return cfg
    from jaxnav.smooth import SmoothingError, check_smoothable

    try:
        check_smoothable(cfg, None)
    except SmoothingError as e:
        raise ValueError(f"entry {entry['name']!r}: smooth: {e}") from None
    return cfg.replace(smoother_tape=True)


def _noise_model(entry: dict):  # noqa: ANN202
    """The entry's ``noise`` file (:mod:`jaxnav.noise_file`), errors naming the entry."""
    from jaxnav.noise_file import NoiseFileError, read_noise_file

    try:
        return read_noise_file(str(entry["noise"]))
    except NoiseFileError as e:
        raise ValueError(f"entry {entry['name']!r}: noise: {e}") from None


#: what a real-data entry may hold besides ``name``, ``dataset`` and ``path``: ``method`` and
#: ``filter`` (the :class:`FilterConfig`), the rest :func:`jaxnav.episodes.real.prepare`'s arguments
_REAL_KEYS = {"name", "dataset", "path", "method", "filter", "features", "duration", "start", "updates", "seed",
              "imu_noise_scale", "max_features", "pixel_sigma", "keyframe_every", "frontend", "noise",
              "smooth", "smooth_passes"}  # fmt: skip


def _real_sequence(entry: dict) -> LoadedSequence:
    """A real-data entry ``{"dataset": "euroc", "path": "MH_05", ...}`` through
    :func:`jaxnav.episodes.real.real_episode`."""
    from jaxnav.episodes.real import real_episode
    from jaxnav.evaluate import filter_config

    extra = set(entry) - _REAL_KEYS
    if extra:
        raise ValueError(f"entry {entry['name']!r}: unknown keys {sorted(extra)}; real-data entries take "
                         f"{sorted(_REAL_KEYS)}")  # fmt: skip
    if "path" not in entry:
        raise ValueError(f"entry {entry['name']!r}: a real-data entry needs a 'path' (a folder, file or 'shared')")
    kw = {
        k: entry[k]
        for k in _REAL_KEYS - {"name", "dataset", "path", "method", "filter", "noise", "smooth", "smooth_passes"}
        if k in entry
    }
    if "noise" in entry:
        kw["noise_model"] = _noise_model(entry)
    if kw.get("start") == "auto":
        kw["start"] = None
    fcfg = filter_config(entry.get("method", "trifocal"), entry.get("updates", "sequential"), **entry.get("filter", {}))
    fcfg = _with_smoother(entry, fcfg)
    ep = real_episode(entry["dataset"], str(entry["path"]), name=entry["name"], **kw)
    return LoadedSequence(entry, ep, fcfg)


def load_sequence(entry: dict) -> LoadedSequence:
    """A manifest entry → :class:`LoadedSequence`: simulated (``"preset"``) or real data
    (``"dataset"``, through :func:`register_dataset`)."""
    if "dataset" in entry:
        ds = entry["dataset"]
        _register_real_datasets()
        if ds not in _DATASETS:
            raise NotSupportedError(
                f"entry {entry.get('name')!r}: real-data entries (dataset {ds!r}) are not supported yet; "
                f"a loader must be registered with jaxnav.batch_manifest.register_dataset({ds!r}, loader)"
            )
        return _DATASETS[ds](entry)
    if "preset" in entry:
        return _sim_sequence(entry)
    raise ValueError(f"entry {entry.get('name')!r} needs a 'preset' (simulated) or a 'dataset' (real data)")


def read_manifest(path: str | Path) -> list[dict]:
    """The entries of a manifest file or folder (see the module docstring), names checked."""
    path = Path(path)
    items: list[tuple[dict, str | None]] = []

    def take(doc: Any, stem: str | None, where: Path) -> None:
        defaults: dict = {}
        if isinstance(doc, dict) and "sequences" in doc:
            defaults, doc = doc.get("defaults", {}), doc["sequences"]
        docs = doc if isinstance(doc, list) else [doc]
        for d in docs:
            if not isinstance(d, dict):
                raise ValueError(f"{where}: every manifest entry must be a JSON object, got {d!r}")
            items.append(({**defaults, **d}, stem if len(docs) == 1 else None))

    if path.is_dir():
        files = [path / "manifest.json"] if (path / "manifest.json").exists() else sorted(path.glob("*.json"))
        if not files:
            raise ValueError(f"{path}: no manifest.json and no *.json entries")
    elif path.exists():
        files = [path]
    else:
        raise ValueError(f"manifest {path} not found")
    for f in files:
        try:
            doc = json.loads(f.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"{f}: not valid JSON ({err})") from None
        take(doc, f.stem if path.is_dir() and f.name != "manifest.json" else None, f)
    entries, names = [], set()
    for i, (e, stem) in enumerate(items):
        name = str(e.get("name") or stem or f"seq-{i:03d}")
        if not _NAME_RE.match(name):
            raise ValueError(f"sequence name {name!r}: use letters, digits, '.', '_' and '-' only")
        if name in names:
            raise ValueError(f"sequence name {name!r} appears twice in the manifest")
        names.add(name)
        entries.append({**e, "name": name})
    return entries


def _entry_hash(entry: dict) -> str:
    return hashlib.sha256(json.dumps(entry, sort_keys=True).encode()).hexdigest()[:16]


def report_path(out: Path, name: str) -> Path:
    return Path(out) / "sequences" / f"{name}.json"


def completed_report(out: Path, entry: dict) -> dict | None:
    """The report of ``entry`` in ``out`` if it is complete and made from the same entry."""
    try:
        rep = json.loads(report_path(out, entry["name"]).read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if isinstance(rep, dict) and rep.get("complete") is True and rep.get("entry_hash") == _entry_hash(entry):
        return rep
    return None


Runner = Callable[[list[LoadedSequence]], list[FilterOutput]]


def _default_runner(seqs: list[LoadedSequence]) -> list[FilterOutput]:
    """Filter one group of equal-shape sequences with :func:`run_many`."""
    from jaxnav.tune import stack_inputs

    out = to_host(run_many(stack_inputs([s.inputs for s in seqs]), seqs[0].config, seqs[0].noise))
    return [jax.tree.map(lambda x: x[i], out) for i in range(len(seqs))]  # noqa: B023


def _sequence_report(s: LoadedSequence, out: FilterOutput, run_s: float, batch: int) -> dict:
    from jaxnav.results import trajectory_accuracy

    est = np.asarray(out.nav.p)
    ep = s.episode
    dof = np.asarray(out.dof)
    return {
        "name": s.name,
        "entry": s.entry,
        "entry_hash": _entry_hash(s.entry),
        "filter_config": dataclasses.asdict(s.config),
        "keyframes": int(est.shape[0]),
        "imu_steps": s.imu_steps,
        **trajectory_accuracy(ep, est),
        "updates": int(np.sum(dof > 0)),
        "nis_per_dof": float(np.asarray(out.nis)[dof > 0].sum() / dof.sum()) if dof.sum() else None,
        "all_finite": bool(np.all(np.asarray(out.finite))),
        "time_s": run_s,  # share of its batch's wall time (the first batch of a kind compiles)
        "batch": batch,
        "devices": jax.device_count(),
        "trajectory": {
            "t_s": ep.kf_t.round(4).tolist(),
            "est_p_m": est.round(6).tolist(),
            "true_p_m": ep.truth_p.round(6).tolist(),
        },  # fmt: skip
        **({"smoothed": _smoothed_report(s, out)} if out.tape is not None else {}),
        "complete": True,
    }


def _smoothed_report(s: LoadedSequence, out: FilterOutput) -> dict:
    """``smoothed`` of a sequence report: the keyframe smoother's ATE (no alignment, m), final
    error and positions, and its passes (:func:`jaxnav.smooth.smooth_iterated`, the entry's
    ``smooth_passes``, default :data:`jaxnav.smooth.SMOOTH_PASSES`)."""
    from jaxnav.results import smoother_passes, trajectory_accuracy
    from jaxnav.smooth import SMOOTH_PASSES, smooth_iterated

    n_passes = int(s.entry.get("smooth_passes", SMOOTH_PASSES))
    sm, _, history = smooth_iterated(s.episode.inputs, s.config, s.episode.noise, n_passes, out=out)
    p = np.asarray(sm.nav.p)
    return {**trajectory_accuracy(s.episode, p), "est_p_m": p.round(6).tolist(),
            "passes": smoother_passes(s.episode, history)}  # fmt: skip


SUMMARY_COLUMNS = (
    "name",
    "source",
    "keyframes",
    "imu_steps",
    "ate_rmse_m",
    "final_position_error_m",
    "time_s",
    "status",
)


def _fmt(x: float | None, digits: int = 4) -> str:
    """A metric for the summary table and the progress line ("n/a" where it is undefined)."""
    return "n/a" if x is None else f"{x:.{digits}f}"


def _summary_row(rep: dict, status: str) -> dict:
    e = rep["entry"]
    src = f"dataset:{e['dataset']}" if "dataset" in e else f"{e.get('preset')}/seed {e.get('seed', 0)}"
    return {"name": rep["name"], "source": src, "keyframes": rep["keyframes"], "imu_steps": rep["imu_steps"],
            "ate_rmse_m": _fmt(rep["ate_rmse_m"]), "final_position_error_m": _fmt(rep["final_position_error_m"]),
            "time_s": f"{rep['time_s']:.3f}", "status": status}  # fmt: skip


def write_summary(out: Path, rows: list[dict]) -> None:
    """``summary.csv`` and ``summary.md`` (written atomically)."""
    import io

    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=SUMMARY_COLUMNS)
    w.writeheader()
    w.writerows(rows)
    write_text_atomic(Path(out) / "summary.csv", buf.getvalue())
    lines = ["| " + " | ".join(SUMMARY_COLUMNS) + " |", "|" + "---|" * len(SUMMARY_COLUMNS)]
    lines += ["| " + " | ".join(str(r[c]) for c in SUMMARY_COLUMNS) + " |" for r in rows]
    write_text_atomic(Path(out) / "summary.md", "\n".join(lines) + "\n")


def run_manifest(
    entries: list[dict],
    out: str | Path,
    *,
    batch_size: int | None = None,
    runner: Runner | None = None,
    workers: int = 0,
    progress: Callable[[str], None] | None = print,
) -> list[dict]:
    """Filter every entry not already done in ``out``; write reports and the summary.

    Sequences with the same filter config, shapes and noise run together in batches of
    ``batch_size`` (default: the device count) through ``runner`` (default :func:`run_many`);
    each sequence's report is written as soon as its batch is done, so an interrupted run
    loses at most one batch.  ``workers > 0``: run the batches in a :class:`WorkerPool` of
    that many processes instead of over this process's devices.  Returns the summary rows
    (status ``"done"`` or ``"skipped"``).
    """
    out = Path(out)
    (out / "sequences").mkdir(parents=True, exist_ok=True)
    pool = WorkerPool(workers) if workers > 0 and runner is None else None
    if runner is None:
        runner = _default_runner if pool is None else partial(_pool_runner, pool)
    try:
        return _run_manifest(entries, out, batch_size or (pool.workers if pool else jax.device_count()), runner,
                             progress, pool)  # fmt: skip
    finally:
        if pool is not None:
            pool.close()


def _pool_runner(pool: WorkerPool, seqs: list[LoadedSequence]) -> list[FilterOutput]:
    from jaxnav.tune import stack_inputs

    out = pool.run(stack_inputs([s.inputs for s in seqs]), seqs[0].config, seqs[0].noise)
    return [jax.tree.map(lambda x: x[i], out) for i in range(len(seqs))]  # noqa: B023


def _run_manifest(
    entries: list[dict],
    out: Path,
    bs: int,
    runner: Runner,
    progress: Callable[[str], None] | None,
    pool: WorkerPool | None,
) -> list[dict]:
    if bs < 1:
        raise ValueError("batch_size must be at least 1")
    say = progress or (lambda _s: None)
    reports: dict[str, tuple[dict, str]] = {}
    todo = []
    for e in entries:
        rep = completed_report(out, e)
        if rep is None:
            todo.append(e)
        else:
            reports[e["name"]] = (rep, "skipped")
    n_total = len(entries)
    where = (
        f"{pool.workers} worker processes" if pool else f"{jax.device_count()} device(s) ({jax.devices()[0].platform})"
    )
    say(f"batch: {n_total} sequences, {len(reports)} already done, {len(todo)} to run on "
        f"{where}, batches of up to {bs}")  # fmt: skip
    t0 = time.perf_counter()
    done = len(reports)
    pending: dict[tuple, list[LoadedSequence]] = {}

    def flush(seqs: list[LoadedSequence]) -> None:
        nonlocal done
        t1 = time.perf_counter()
        outs = runner(seqs)
        dt = (time.perf_counter() - t1) / len(seqs)
        for s, o in zip(seqs, outs, strict=True):
            rep = _sequence_report(s, o, dt, len(seqs))
            write_report(report_path(out, s.name), rep)
            reports[s.name] = (rep, "done")
            done += 1
            say(f"[{done}/{n_total}] {s.name}: ATE {_fmt(rep['ate_rmse_m'], 3)} m, "
                f"{rep['keyframes']} keyframes, {dt:.2f} s")  # fmt: skip

    # load lazily: a batch runs as soon as `bs` sequences of one kind (config, shapes,
    # noise) are ready, so memory holds at most one batch per kind
    for e in todo:
        s = load_sequence(e)
        group = pending.setdefault(s.group_key(), [])
        group.append(s)
        if len(group) == bs:
            flush(group)
            group.clear()
    for group in pending.values():
        if group:
            flush(group)
    rows = [_summary_row(*reports[e["name"]]) for e in entries]
    write_summary(out, rows)
    say(f"wrote {out / 'summary.csv'} and {out / 'summary.md'} ({time.perf_counter() - t0:.1f} s)")
    return rows
