"""SIFT vs ICIMGP on loop updates, the paper's comparison (its Section on ICIMGP features).

The paper ran the trifocal filter in loop-update mode on 1LoopDown with SIFT and with ICIMGP
features and compared the position error.  Its images are not public, so here the views are
rendered: the Grace Hopper photograph on the floor under the real Vicon trajectory (real IMU),
with the 752x480 downward camera of ``jaxnav run sfly --features rendered``.  Loop pairs are
chosen by revisit of the true camera pose (``jaxnav.pipeline.centre_loop_finder``); the front
end (SIFT keypoints, either descriptor, ratio test, essential RANSAC, chaining) decides which
features exist.  ICIMGP is this project's reconstruction (``jaxnav.vision.icimgp``): no public
definition of the paper's descriptor exists.

Printed per descriptor: sequential and loop triplets scheduled, matches per loop triplet,
the fraction of loop features the filter's gate kept, and the trifocal ATE (no alignment)
with sequential updates only and with loop updates as well; ``--out DIR`` also writes
``loop_descriptors.json`` and ``loop_descriptors.png`` (position error against time).

Run: ``OPENBLAS_NUM_THREADS=1 python benchmarks/loop_descriptors.py [--out DIR]`` (about 4
min here the first time; the front end's disk cache makes reruns fast).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import jax
import numpy as np

from jaxnav.jax_setup import configure_jax

configure_jax()  # float64 and the compilation cache (a study, not a timing)

from jaxnav.episodes.load import load_dataset
from jaxnav.episodes.real import prepare
from jaxnav.evaluate import run_method
from jaxnav.results import summarize


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--loop-min-age", type=float, default=6.0, help="s between a loop pair and the third view")
    ap.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "jaxnav-loop-descriptors")
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args()
    seq, tracks = load_dataset("sfly", "shared")
    rows, curves = {}, {}
    for desc in ("sift", "icimgp"):
        t0 = time.perf_counter()
        prep = prepare("sfly", seq, features="rendered", updates="both", frontend=desc, cache_dir=a.cache,
                          loop_min_age=a.loop_min_age)  # fmt: skip
        t_prep = time.perf_counter() - t0
        sch = prep.inputs.schedule
        do_loop = np.asarray(sch.do_loop)
        loop_n = np.asarray(sch.loop_mask).sum(1)[do_loop]
        seq_n = np.asarray(sch.seq_mask).sum(1)[np.asarray(sch.do_seq)]
        both = run_method(prep, "trifocal", timing=False)
        no_loops = sch._replace(do_loop=jax.numpy.zeros_like(sch.do_loop))
        prep_seq = dataclasses.replace(prep, inputs=prep.inputs._replace(schedule=no_loops),
                                       provenance={**prep.provenance, "updates": "sequential"})  # fmt: skip
        seq_only = run_method(prep_seq, "trifocal", timing=False)
        loop_used = np.asarray(both.out.feature_used[:, 1]).sum(1)[do_loop]
        row = {
            "sequential_triplets": int(np.asarray(sch.do_seq).sum()),
            "matches_per_sequential_triplet_mean": float(seq_n.mean()) if len(seq_n) else 0.0,
            "loop_triplets": int(do_loop.sum()),
            "matches_per_loop_triplet_mean": float(loop_n.mean()) if len(loop_n) else 0.0,
            "matches_per_loop_triplet_min": int(loop_n.min()) if len(loop_n) else 0,
            "loop_features_kept_by_gate": float(loop_used.sum() / max(loop_n.sum(), 1)),
            "ate_sequential_m": summarize(prep, seq_only)["ate_rmse_m"],
            "ate_with_loops_m": summarize(prep, both)["ate_rmse_m"],
            "final_error_with_loops_m": summarize(prep, both)["final_position_error_m"],
            "prepare_s": t_prep,
        }
        rows[desc] = row
        curves[desc] = (prep.kf_t - prep.kf_t[0], both.pos_err, seq_only.pos_err, do_loop)
        print(f"{desc}: prepared in {t_prep:.0f} s", flush=True)
    print(f"\n1LoopDown rendered, trifocal, loop pairs >= {a.loop_min_age:g} s apart\n")
    keys = list(next(iter(rows.values())))
    print(f"{'':38s} {'SIFT':>10s} {'ICIMGP':>10s}")
    for k in keys:
        print(f"{k:38s} " + " ".join(f"{rows[d][k]:10.3f}" if isinstance(rows[d][k], float) else f"{rows[d][k]:10}"
                                     for d in ("sift", "icimgp")))  # fmt: skip
    if a.out is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        a.out.mkdir(parents=True, exist_ok=True)
        (a.out / "loop_descriptors.json").write_text(json.dumps(rows, indent=2))
        fig, ax = plt.subplots(figsize=(7, 3.5))
        for desc, color in (("sift", "tab:blue"), ("icimgp", "tab:red")):
            t, e_both, e_seq, do_loop = curves[desc]
            ax.plot(t, e_seq, ":", color=color, lw=2, label=f"{desc.upper()}, sequential only")
            ax.plot(t, e_both, "-", color=color, lw=1, label=f"{desc.upper()}, with loop updates")
            ax.plot(t[do_loop], e_both[do_loop], "k|", ms=8)
        ax.set_xlabel("time since the first keyframe [s]")
        ax.set_ylabel("position error [m]")
        ax.set_title("1LoopDown, rendered views, trifocal (| = loop update)")
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(a.out / "loop_descriptors.png", dpi=120)
        print(f"wrote {a.out / 'loop_descriptors.json'} and loop_descriptors.png")


if __name__ == "__main__":
    main()
