"""The noise file (``noise.json``): one format for a noise model that every command reads
(``jaxnav run --noise``, ``jaxnav simulate --noise``, ``jaxnav batch`` entries' ``noise``,
``jaxnav tune --init``) and ``jaxnav tune`` writes.

Every value is named with its physical unit (the names of :data:`jaxnav.tune.PHYSICAL_KEYS`,
MATH.md §4.3 units)::

    {
      "format": "jaxnav-noise/1",
      "imu": {
        "accel_noise_density_m_s2_per_sqrt_hz": 0.002,
        "gyro_noise_density_rad_s_per_sqrt_hz": 0.00017,
        "accel_bias_random_walk_m_s3_per_sqrt_hz": 0.003,
        "gyro_bias_random_walk_rad_s2_per_sqrt_hz": 1.9e-05,
        "accel_bias_correlation_time_s": null,          (optional; null or absent: random walk)
        "gyro_bias_correlation_time_s": null,
        "rate_hz": 200.0                                (optional: the IMU rate it was tuned at)
      },
      "pixel_sigma_px": {"klt": 0.3, "synthetic": 1.0}, (or one number for every front end)
      "initial_sigma_scale": 1.0,                       (optional, default 1)
      "provenance": {...}                               (optional: data, loss, steps, git revision)
    }

``pixel_sigma_px`` is keyed by the feature source it was tuned for: a front end (``klt``,
``sift``, ``icimgp``), ``tracks`` or ``synthetic``.  The densities are continuous-time, but a
density tuned on one IMU rate absorbs that rate's discretization and vibration spectrum, so a
file that records ``rate_hz`` is refused for data more than 10 % off it.

Bad input gets a :class:`NoiseFileError` naming the file and the field: an unknown field, a
missing one, a value that is not a positive finite number, a wrong format tag, a pixel σ for
no front end the run uses, an IMU rate that does not match.
"""

from __future__ import annotations

import json
import math
import subprocess
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

FORMAT = "jaxnav-noise/1"
#: the IMU fields (densities and correlation times: :data:`jaxnav.tune.PHYSICAL_KEYS`), units in the names
IMU_DENSITIES = (
    "accel_noise_density_m_s2_per_sqrt_hz",
    "gyro_noise_density_rad_s_per_sqrt_hz",
    "accel_bias_random_walk_m_s3_per_sqrt_hz",
    "gyro_bias_random_walk_rad_s2_per_sqrt_hz",
)
IMU_TIMES = ("accel_bias_correlation_time_s", "gyro_bias_correlation_time_s")
IMU_FIELDS = (*IMU_DENSITIES, *IMU_TIMES, "rate_hz")
TOP_FIELDS = ("format", "imu", "pixel_sigma_px", "initial_sigma_scale", "provenance")
#: the keys of a per-source pixel σ
PIXEL_SOURCES = ("klt", "sift", "icimgp", "tracks", "synthetic")
#: how far the data's IMU rate may be from the file's ``rate_hz``
RATE_TOLERANCE = 0.10


class NoiseFileError(ValueError):
    """A noise file that cannot be used (the message names the file and the field)."""


@dataclass(frozen=True)
class NoiseModel:
    """A noise model read from (or to be written to) a noise file.

    ``imu``: the IMU fields of the module docstring (densities; correlation times ``inf`` for a
    random walk); ``rate_hz`` the IMU rate it was tuned at (``None``: any); ``pixel_sigma_px``
    per feature source (:data:`PIXEL_SOURCES`; key ``"*"``: every source);
    ``initial_sigma_scale`` the factor on the initial standard deviations; ``provenance`` free
    text fields; ``source`` where it came from (the file's path), for reports."""

    imu: dict[str, float]
    pixel_sigma_px: dict[str, float]
    rate_hz: float | None = None
    initial_sigma_scale: float = 1.0
    provenance: dict[str, Any] = field(default_factory=dict)
    source: str = ""

    def imu_noise(self):  # noqa: ANN201
        """The :class:`jaxnav.types.ImuNoise` of the file."""
        from jaxnav.types import ImuNoise

        d = self.imu
        return ImuNoise(d[IMU_DENSITIES[0]], d[IMU_DENSITIES[1]], d[IMU_DENSITIES[2]], d[IMU_DENSITIES[3]],
                        d.get(IMU_TIMES[0], math.inf), d.get(IMU_TIMES[1], math.inf))  # fmt: skip

    def pixel_sigma(self, source: str) -> float:
        """The pixel σ for feature ``source`` (:data:`PIXEL_SOURCES`), px; refused when the file
        has none for it."""
        if source in self.pixel_sigma_px:
            return self.pixel_sigma_px[source]
        if "*" in self.pixel_sigma_px:
            return self.pixel_sigma_px["*"]
        raise NoiseFileError(
            f"{self.source or 'noise model'}: pixel_sigma_px has no value for the feature source {source!r} "
            f"(it has {sorted(self.pixel_sigma_px)}); add one, or give --pixel-sigma"
        )

    def check_rate(self, rate_hz: float, where: str = "the data") -> None:
        """Refuse data whose IMU rate is more than :data:`RATE_TOLERANCE` off ``rate_hz``."""
        if self.rate_hz is not None and abs(rate_hz - self.rate_hz) > RATE_TOLERANCE * self.rate_hz:
            raise NoiseFileError(
                f"{self.source or 'noise model'}: imu.rate_hz: a noise for a {self.rate_hz:g} Hz IMU, but {where} "
                f"runs at {rate_hz:.4g} Hz (a tuned density absorbs its rate's discretization: tune again for this IMU)"
            )

    def filter_noise(self, source: str, pixel_sigma: float | None = None):  # noqa: ANN201
        """The :class:`jaxnav.types.FilterNoise` for feature ``source`` (``pixel_sigma`` overrides)."""
        import jax.numpy as jnp

        from jaxnav.types import FilterNoise

        sigma = self.pixel_sigma(source) if pixel_sigma is None else pixel_sigma
        return FilterNoise(self.imu_noise(), jnp.asarray(float(sigma)), float(self.initial_sigma_scale))

    def to_json(self) -> dict[str, Any]:
        """The file's content (module docstring)."""
        imu: dict[str, Any] = {k: self.imu[k] for k in IMU_DENSITIES}
        for k in IMU_TIMES:
            v = self.imu.get(k, math.inf)
            imu[k] = None if math.isinf(v) else v
        imu["rate_hz"] = self.rate_hz
        px: Any = dict(self.pixel_sigma_px)
        if set(px) == {"*"}:
            px = px["*"]
        return {"format": FORMAT, "imu": imu, "pixel_sigma_px": px, "initial_sigma_scale": self.initial_sigma_scale,
                "provenance": self.provenance}  # fmt: skip

    def report(self) -> dict[str, Any]:
        """What a command's ``report.json`` records of the noise it used, with its source."""
        return {"source": f"file {self.source}" if self.source else "noise model", **self.to_json()}


def _positive(path: str, name: str, v: object) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(float(v)) or float(v) <= 0.0:
        raise NoiseFileError(f"{path}: {name}: expected a positive finite number, got {v!r}")
    return float(v)


def parse(data: object, path: str = "noise.json") -> NoiseModel:
    """Check and read a noise file's content (module docstring); ``path`` names it in errors."""
    if not isinstance(data, dict):
        raise NoiseFileError(f"{path}: expected a JSON object with fields {list(TOP_FIELDS)}")
    for k in data:
        if k not in TOP_FIELDS:
            raise NoiseFileError(f"{path}: unknown field {k!r} (expected {list(TOP_FIELDS)})")
    fmt = data.get("format", FORMAT)
    if fmt != FORMAT:
        raise NoiseFileError(f"{path}: format: expected {FORMAT!r}, got {fmt!r}")
    imu_in = data.get("imu")
    if not isinstance(imu_in, dict):
        raise NoiseFileError(f"{path}: imu: expected an object with fields {list(IMU_FIELDS)}")
    for k in imu_in:
        if k not in IMU_FIELDS:
            hint = " (densities are named with their units, e.g. accel_noise_density_m_s2_per_sqrt_hz)"
            raise NoiseFileError(f"{path}: imu.{k}: unknown field{hint}; expected {list(IMU_FIELDS)}")
    imu: dict[str, float] = {}
    for k in IMU_DENSITIES:
        if k not in imu_in:
            raise NoiseFileError(f"{path}: imu.{k}: missing (expected {list(IMU_DENSITIES)})")
        imu[k] = _positive(path, f"imu.{k}", imu_in[k])
    for k in IMU_TIMES:
        v = imu_in.get(k)
        imu[k] = math.inf if v is None else _positive(path, f"imu.{k}", v)
    rate = imu_in.get("rate_hz")
    rate_hz = None if rate is None else _positive(path, "imu.rate_hz", rate)
    if "pixel_sigma_px" not in data:
        raise NoiseFileError(
            f"{path}: pixel_sigma_px: missing (one number, or one per source of {list(PIXEL_SOURCES)})"
        )
    px_in = data["pixel_sigma_px"]
    if isinstance(px_in, dict):
        if not px_in:
            raise NoiseFileError(f"{path}: pixel_sigma_px: empty (give one per source of {list(PIXEL_SOURCES)})")
        px = {}
        for k, v in px_in.items():
            if k not in PIXEL_SOURCES:
                raise NoiseFileError(
                    f"{path}: pixel_sigma_px.{k}: unknown feature source (expected {list(PIXEL_SOURCES)})"
                )
            px[k] = _positive(path, f"pixel_sigma_px.{k}", v)
    else:
        px = {"*": _positive(path, "pixel_sigma_px", px_in)}
    scale = _positive(path, "initial_sigma_scale", data.get("initial_sigma_scale", 1.0))
    prov = data.get("provenance", {})
    if not isinstance(prov, dict):
        raise NoiseFileError(f"{path}: provenance: expected an object, got {type(prov).__name__}")
    return NoiseModel(imu, px, rate_hz, scale, prov, path)


def read_noise_file(path: str | Path) -> NoiseModel:
    """Read and check a noise file; every problem is a :class:`NoiseFileError` naming it."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise NoiseFileError(f"{p}: cannot read the noise file ({e.strerror or e})") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise NoiseFileError(f"{p}: line {e.lineno}: not valid JSON ({e.msg})") from None
    return parse(data, str(p))


def write_noise_file(path: str | Path, model: NoiseModel, *, overwrite: bool = False) -> Path:
    """Write ``model`` to ``path`` (refusing to replace an existing file unless ``overwrite``)."""
    p = Path(path)
    if p.exists() and not overwrite:
        raise NoiseFileError(f"{p}: exists; not overwritten")
    p.write_text(json.dumps(model.to_json(), indent=2) + "\n")
    return p


def from_physical(values: dict[str, float], pixel_sigma_px: dict[str, float], *, rate_hz: float | None = None,
                  provenance: dict[str, Any] | None = None) -> NoiseModel:  # fmt: skip
    """A :class:`NoiseModel` from :meth:`jaxnav.tune.NoiseParams.physical` values (the P0 scale
    is ``initial_sigma_scale``) and the pixel σ per feature source."""
    imu = {k: float(values[k]) for k in IMU_DENSITIES}
    for k in IMU_TIMES:
        imu[k] = float(values.get(k, math.inf))
    return NoiseModel(imu, dict(pixel_sigma_px), rate_hz, float(values.get("initial_sigma_scale", 1.0)),
                      dict(provenance or {}))  # fmt: skip


def git_revision() -> str | None:
    """The git revision of the jaxnav checkout (``None`` outside one), for provenance."""
    try:
        r = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=Path(__file__).resolve().parent,
                           capture_output=True, text=True, timeout=5)  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return None
    return r.stdout.strip() or None if r.returncode == 0 else None


def feature_source(features: str, frontend: str | None) -> str:
    """The :data:`PIXEL_SOURCES` key of a run: its front end for images and renders, else
    ``tracks`` or ``synthetic``."""
    if features in ("images", "rendered"):
        return frontend or ("klt" if features == "images" else "sift")
    return features
