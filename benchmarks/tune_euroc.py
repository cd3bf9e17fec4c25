"""Noise tuning on real EuRoC IMU data with synthetic features (issue 6, real-IMU part).

Run: ``OPENBLAS_NUM_THREADS=1 python benchmarks/tune_euroc.py [--steps 40]`` (about 5 min
here).  It tunes the IMU noise densities of the trifocal filter on 20 s segments of V1_02
and V1_03 (real IMU, a synthetic camera along the real ground truth, ``jaxnav.pipeline``),
starting from the datasheet values in EuRoC's ``imu0/sensor.yaml``.  Each loss runs once:
``nll``, which needs no truth, and ``position``.  It then compares the position RMSE (ATE
without alignment) on those segments and on held-out V1_01 and V2_01 with the datasheet
and the tuned values.  The pixel σ (1 px, synthetic) and the P0 scale are held fixed.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)

from jaxnav.datasets import load_shared_euroc  # noqa: E402
from jaxnav.filter import FilterConfig, run_filter  # noqa: E402
from jaxnav.pipeline import prepare  # noqa: E402
from jaxnav.tune import NoiseParams, TuneConfig, stack_inputs, tune  # noqa: E402
from jaxnav.types import NavState  # noqa: E402

K, L, M = 100, 44, 48  # 20 s of 0.2 s keyframes, IMU steps per interval, feature slots


def _prep(name: str, seed: int):  # noqa: ANN202
    return prepare("euroc", load_shared_euroc(name), features="synthetic", start=None, num_keyframes=K, pad_to=L,
                   max_features=M, seed=seed)  # fmt: skip


def _ate(p, noise) -> float:  # noqa: ANN001
    out = run_filter(p.inputs, FilterConfig(), noise)
    e = np.linalg.norm(np.asarray(out.nav.p) - p.truth_p, axis=1)[p.truth_valid]
    return float(np.sqrt(np.mean(e**2)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=40)
    a = ap.parse_args()
    train = [_prep(n, i) for i, n in enumerate(("V1_02", "V1_03"))]
    held = [_prep(n, 100 + i) for i, n in enumerate(("V1_01", "V2_01"))]
    sheet = NoiseParams.from_noise(train[0].noise)
    inputs = stack_inputs([p.inputs for p in train])
    z = jnp.zeros((K, 3))
    truth = stack_inputs([NavState(jnp.asarray(p.truth_p), z, jnp.zeros((K, 3, 3)), z, z) for p in train])
    tuned = {}
    for loss in ("nll", "position"):
        tc = TuneConfig(loss=loss, steps=a.steps, learning_rate=0.15, fixed=("log_P0_scale", "log_pixel_sigma"))
        tuned[loss] = tune(sheet, inputs, FilterConfig(), tc, truth=truth).final
    keys = list(sheet.physical())[:4]
    print("IMU noise densities (datasheet = EuRoC imu0/sensor.yaml)\n")
    print(f"{'parameter':42s} {'datasheet':>10s} {'nll-tuned':>10s} {'pos-tuned':>10s}")
    for k in keys:
        print(f"{k:42s} {sheet.physical()[k]:10.3g} {tuned['nll'].physical()[k]:10.3g} "
              f"{tuned['position'].physical()[k]:10.3g}")  # fmt: skip
    print(f"\nposition RMSE [m] of the trifocal filter over {K * 0.2:g} s segments\n")
    print(f"{'sequence':18s} {'datasheet':>10s} {'nll-tuned':>10s} {'pos-tuned':>10s}")
    for p, role in [(p, "train") for p in train] + [(p, "held out") for p in held]:
        row = [_ate(p, n.to_noise()) for n in (sheet, tuned["nll"], tuned["position"])]
        print(f"{p.name + ' (' + role + ')':18s} " + " ".join(f"{x:10.3f}" for x in row))


if __name__ == "__main__":
    main()
