"""Reader for the EqVIO replay CSV of gtsam (``eqvio_processed_30s.csv``): real IMU + real feature tracks.

The file (``../shared/data/gtsam_eqvio_V1_01_easy_30s``, from the PyPI ``gtsam`` 4.3.0
wheel, ``gtsam/Data/``) holds the first 30 s of EuRoC V1_01_easy: every IMU sample and the
feature tracks of EqVIO's front end (van Goor & Mahony) on the real cam0 images.  Format, from
its README and from gtsam's own parser (``gtsam_unstable/navigation/EqVIOCsv.cpp``,
``readEqVIOCsv``), which this reader follows but checks more strictly:

* One CSV header line naming 22 columns:
  ``row_type,t_abs,t_rel,seq,frame_idx,landmark_id,gx,gy,gz,ax,ay,az,bgx,bgy,bgz,bax,bay,baz,u_norm,v_norm,key,value``.
  Columns are found by name; every row has the header's number of cells (empty = unused).
* ``row_type = meta``: ``key,value`` pairs: ``format_version``, ``measurement_space``
  (``normalized``: the only one supported), ``source_mode``, ``dataset_path``,
  ``duration_sec``, ``t0_abs`` [s], camera ``camera_fx camera_fy camera_cx camera_cy`` [px],
  and ``T_ci_tx ty tz`` [m] ``T_ci_qw qx qy qz``: the pose of the camera in the IMU frame, i.e.
  jaxnav's ``C_c^b`` (quaternion, scalar first) and lever arm ``ℓ^b`` (equal to EuRoC cam0
  ``T_BS``).  ``eqf.*`` keys are EqVIO filter tuning values, not measurements; they are kept
  in :attr:`FeatureTracks.meta` only.
* ``row_type = imu``: ``t_abs`` [s], ``gx gy gz`` [rad/s], ``ax ay az`` [m/s²] in the IMU
  (body) frame, specific force; ``bg* ba*`` are bias *velocities* (all 0 here, ignored).
  200 Hz, identical to EuRoC V1_01 ``imu0/data.csv``.
* ``row_type = vision_feature``: one row per observation, ``t_abs`` [s], ``frame_idx``,
  ``landmark_id`` (track id, int), ``u_norm v_norm`` = **normalized, undistorted** image
  coordinates ``(x/z, y/z)`` in the cam0 frame c (MATH.md §1.3; the lens distortion was
  removed by EqVIO's front end).  All rows of one frame share ``seq``, ``frame_idx`` and
  ``t_abs``; 20 Hz.
* ``seq`` orders the events (a frame's rows carry one ``seq``, each IMU row its own): at
  equal times the frame comes before the IMU sample.

Pixels, where wanted, are ``K (x, y, 1)ᵀ`` with the file's intrinsics: *undistorted* pixels.
The image size is not in the file; EuRoC cam0 is 752 x 480 (its ``sensor.yaml``), which the
camera object assumes (said in the notes).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from jaxnav.camera import PinholeCamera
from jaxnav.datasets._table import DataError
from jaxnav.datasets.euroc import EUROC_GRAVITY, read_groundtruth
from jaxnav.datasets.paths import data_root
from jaxnav.rotations import quat_wxyz_to_dcm
from jaxnav.types import GroundTruth, Sequence

#: The shared copy, relative to the data folder.
SHARED_EQVIO = Path("gtsam_eqvio_V1_01_easy_30s") / "gtsam-4.3.0-wheel" / "gtsam" / "Data" / "eqvio_processed_30s.csv"

#: Ground truth for the shared copy (EuRoC V1_01 at 20 Hz, stamped at exactly the frame times).
SHARED_EQVIO_TRUTH = Path("euroc_imu_groundtruth") / "rpng_open_vins" / "ov_data" / "euroc_mav" / "V1_01_easy.csv"

EQVIO_COLUMNS = (
    "row_type", "t_abs", "t_rel", "seq", "frame_idx", "landmark_id", "gx", "gy", "gz", "ax", "ay", "az",
    "bgx", "bgy", "bgz", "bax", "bay", "baz", "u_norm", "v_norm", "key", "value",
)  # fmt: skip

#: EuRoC cam0 image size (not stored in the EqVIO file).
EUROC_CAM0_SIZE = (752, 480)


@dataclass
class FeatureTracks:
    """Feature observations per camera frame.

    Attributes:
        t: frame times ``(F,)`` s, strictly increasing (the IMU clock).
        frame_idx: the file's frame index ``(F,)`` int.
        ids: per frame, track (landmark) ids ``(n_k,)`` int64, increasing.
        xy: per frame, **normalized undistorted** coordinates ``(n_k, 2)`` = ``(x/z, y/z)`` in
            the camera frame c, matching ``ids``.
        camera: pinhole intrinsics (no distortion: the coordinates are undistorted), if known.
        R_cb: camera-to-body rotation ``C_c^b`` ``(3, 3)``, if known.
        lever_arm: optical centre in the body frame ``ℓ^b`` ``(3,)`` m, if known.
        meta: the file's ``key -> value`` metadata, as text.
        source: the file read.
    """

    t: np.ndarray
    frame_idx: np.ndarray
    ids: list[np.ndarray]
    xy: list[np.ndarray]
    camera: PinholeCamera | None = None
    R_cb: np.ndarray | None = None
    lever_arm: np.ndarray | None = None
    meta: dict[str, str] = field(default_factory=dict)
    source: str = ""

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @property
    def n_observations(self) -> int:
        """Total number of observations over all frames."""
        return int(sum(len(i) for i in self.ids))

    def landmark_ids(self) -> np.ndarray:
        """All track ids seen, ``(L,)`` int64 increasing."""
        return np.unique(np.concatenate(self.ids)) if self.ids else np.zeros(0, np.int64)

    def track_lengths(self) -> tuple[np.ndarray, np.ndarray]:
        """``(ids (L,), number of frames observing each (L,))``."""
        return np.unique(np.concatenate(self.ids), return_counts=True)

    def frame(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """``(ids (n_k,), xy (n_k, 2))`` of frame ``k`` (0-based position, not ``frame_idx``)."""
        return self.ids[k], self.xy[k]

    def nearest_frame(self, t: float) -> int:
        """Position of the frame whose time is nearest to ``t`` s."""
        j = int(np.searchsorted(self.t, t))
        if j <= 0:
            return 0
        if j >= len(self.t):
            return len(self.t) - 1
        return j if self.t[j] - t < t - self.t[j - 1] else j - 1

    def common(self, k1: int, k2: int, k3: int) -> tuple[np.ndarray, np.ndarray]:
        """Tracks seen in all three frames: ``(ids (M,), xy (M, 3, 2))``, ``xy[:, j]`` in frame ``kj``.

        Normalized undistorted coordinates, the input the three-view constraints take
        (MATH.md §1.3, §5).
        """
        ids = np.intersect1d(np.intersect1d(self.ids[k1], self.ids[k2]), self.ids[k3])
        out = np.empty((len(ids), 3, 2))
        for j, k in enumerate((k1, k2, k3)):
            out[:, j] = self.xy[k][np.searchsorted(self.ids[k], ids)]
        return ids, out

    def pixels(self, k: int) -> np.ndarray:
        """Undistorted pixel coordinates ``K (x, y, 1)ᵀ`` of frame ``k``, ``(n_k, 2)`` px."""
        if self.camera is None:
            raise ValueError("FeatureTracks.pixels: no camera intrinsics in this file")
        c = self.camera
        x, y = self.xy[k][:, 0], self.xy[k][:, 1]
        return np.stack([c.fx * x + c.skew * y + c.cx, c.fy * y + c.cy], axis=1)


def _num(cell: str, what: str, where: str, *, integer: bool = False) -> float:
    if cell == "":
        raise DataError(f"{where}: empty {what}")
    try:
        v = float(int(cell)) if integer else float(cell)
    except ValueError:
        raise DataError(f"{where}: {what} {cell!r} is not {'an integer' if integer else 'a number'}") from None
    return v


def read_eqvio(path: str | Path | None = None, *, drop_bad_rows: bool = False,
               name: str = "V1_01_easy_30s") -> tuple[Sequence, FeatureTracks]:  # fmt: skip
    """Read an EqVIO replay CSV (default: the shared copy) into ``(Sequence, FeatureTracks)``.

    The :class:`Sequence` holds the IMU, ``cam_t`` = the frame times, the camera (pinhole,
    no distortion), ``R_cb`` and ``lever_arm``; no ground truth (see
    :func:`load_shared_eqvio`).  Every problem is a :class:`DataError` naming the file and
    line: missing file or header column, wrong cell count, unknown ``row_type``, a cell that
    does not parse, NaN, IMU or frame times not increasing, a frame whose rows disagree on
    ``t_abs``/``seq``, a duplicate track id in a frame, unsupported ``measurement_space``,
    a non-unit ``T_ci`` quaternion.  With ``drop_bad_rows=True`` IMU and feature rows with
    NaN / bad numbers / non-increasing IMU time are dropped instead, each listed in
    ``Sequence.notes``.
    """
    path = Path(path) if path is not None else data_root() / SHARED_EQVIO
    what = "EqVIO CSV"
    if not path.is_file():
        raise DataError(f"{what}: file not found: {path}")
    with open(path, newline="", encoding="utf-8") as fh:
        rows = list(csv.reader(fh))
    if not rows:
        raise DataError(f"{what}: {path}: empty file (expected a header line)")
    header = [h.strip() for h in rows[0]]
    col = {h: i for i, h in enumerate(header)}
    missing = [c for c in EQVIO_COLUMNS if c not in col]
    if missing:
        raise DataError(f"{what}: {path}:1: header lacks column(s) {missing}; expected {','.join(EQVIO_COLUMNS)}")
    ncol = len(header)
    meta: dict[str, str] = {}
    imu_t: list[float] = []
    imu_v: list[list[float]] = []
    frames: dict[int, tuple[int, float, int, int]] = {}  # seq -> (frame_idx, t, first line, position)
    obs: list[list[tuple[int, float, float]]] = []
    notes: list[str] = []

    def bad(where: str, msg: str) -> None:
        if not drop_bad_rows:
            raise DataError(f"{what}: {where}: {msg} (pass drop_bad_rows=True to skip such rows)")
        notes.append(f"dropped row {where}: {msg}")

    for lineno, cells in enumerate(rows[1:], start=2):
        if not cells or all(c.strip() == "" for c in cells):
            continue
        where = f"{path}:{lineno}"
        if len(cells) != ncol:
            raise DataError(f"{what}: {where}: expected {ncol} cells (as in the header), found {len(cells)}")
        cells = [c.strip() for c in cells]
        kind = cells[col["row_type"]]
        if kind == "meta":
            key = cells[col["key"]]
            if key:
                meta[key] = cells[col["value"]]
            continue
        if kind == "imu":
            try:
                t = _num(cells[col["t_abs"]], "t_abs", where)
                v = [_num(cells[col[k]], k, where) for k in ("gx", "gy", "gz", "ax", "ay", "az")]
            except DataError as e:
                bad(where, str(e).removeprefix(f"{where}: "))
                continue
            if not all(math.isfinite(x) for x in [t, *v]):
                bad(where, "NaN or infinite IMU value")
                continue
            if imu_t and t <= imu_t[-1]:
                bad(where, f"IMU time {t!r} does not increase (previous IMU row: {imu_t[-1]!r})")
                continue
            imu_t.append(t)
            imu_v.append(v)
            continue
        if kind == "vision_feature":
            seq = int(_num(cells[col["seq"]], "seq", where, integer=True))
            fidx = int(_num(cells[col["frame_idx"]], "frame_idx", where, integer=True))
            t = _num(cells[col["t_abs"]], "t_abs", where)
            if not math.isfinite(t):
                raise DataError(f"{what}: {where}: NaN or infinite t_abs")
            if seq not in frames:
                if frames:
                    last = max(frames.values(), key=lambda f: f[3])
                    if t <= last[1]:
                        raise DataError(f"{what}: {where}: frame time {t!r} does not increase "
                                        f"(previous frame {last[0]} at {last[1]!r}, line {last[2]})")  # fmt: skip
                    if fidx in {f[0] for f in frames.values()}:
                        raise DataError(f"{what}: {where}: frame_idx {fidx} used by two frames")
                frames[seq] = (fidx, t, lineno, len(obs))
                obs.append([])
            f0 = frames[seq]
            if f0[0] != fidx or abs(f0[1] - t) > 1e-9:
                raise DataError(f"{what}: {where}: frame_idx/t_abs ({fidx}, {t!r}) disagree with the first row of "
                                f"seq {seq} at line {f0[2]} ({f0[0]}, {f0[1]!r})")  # fmt: skip
            if f0[3] != len(obs) - 1:
                raise DataError(f"{what}: {where}: rows of frame seq {seq} are not contiguous (started line {f0[2]})")
            try:
                lid = int(_num(cells[col["landmark_id"]], "landmark_id", where, integer=True))
                u = _num(cells[col["u_norm"]], "u_norm", where)
                v_ = _num(cells[col["v_norm"]], "v_norm", where)
            except DataError as e:
                bad(where, str(e).removeprefix(f"{where}: "))
                continue
            if not (math.isfinite(u) and math.isfinite(v_)):
                bad(where, f"NaN or infinite coordinates of landmark {lid}")
                continue
            if any(o[0] == lid for o in obs[f0[3]]):
                raise DataError(f"{what}: {where}: landmark_id {lid} appears twice in frame {fidx}")
            obs[f0[3]].append((lid, u, v_))
            continue
        raise DataError(f"{what}: {where}: unknown row_type {kind!r} (expected meta, imu or vision_feature)")

    space = meta.get("measurement_space", "normalized")
    if space != "normalized":
        raise DataError(f"{what}: {path}: measurement_space {space!r} is not supported (expected 'normalized')")
    if not imu_t:
        raise DataError(f"{what}: {path}: no imu rows")
    if not frames:
        raise DataError(f"{what}: {path}: no vision_feature rows")

    order = sorted(frames.values(), key=lambda f: f[3])
    ids: list[np.ndarray] = []
    xy: list[np.ndarray] = []
    for f in order:
        o = sorted(obs[f[3]])
        ids.append(np.asarray([a[0] for a in o], dtype=np.int64))
        xy.append(np.asarray([[a[1], a[2]] for a in o], dtype=np.float64).reshape(-1, 2))

    camera = None
    if all(k in meta for k in ("camera_fx", "camera_fy", "camera_cx", "camera_cy")):
        try:
            fx, fy, cx, cy = (float(meta[k]) for k in ("camera_fx", "camera_fy", "camera_cx", "camera_cy"))
        except ValueError:
            raise DataError(f"{what}: {path}: camera_fx/fy/cx/cy must be numbers") from None
        camera = PinholeCamera(fx=fx, fy=fy, cx=cx, cy=cy, width=EUROC_CAM0_SIZE[0], height=EUROC_CAM0_SIZE[1])
    R_cb = lever = None
    tkeys = ("T_ci_tx", "T_ci_ty", "T_ci_tz", "T_ci_qw", "T_ci_qx", "T_ci_qy", "T_ci_qz")
    if all(k in meta for k in tkeys):
        try:
            tx, ty, tz, qw, qx, qy, qz = (float(meta[k]) for k in tkeys)
        except ValueError:
            raise DataError(f"{what}: {path}: T_ci_* must be numbers") from None
        qn = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        if abs(qn - 1.0) > 1e-6:
            raise DataError(f"{what}: {path}: T_ci quaternion has norm {qn:.6f}, expected 1")
        R_cb = quat_wxyz_to_dcm(np.array([qw, qx, qy, qz]))
        lever = np.array([tx, ty, tz])

    tracks = FeatureTracks(
        t=np.asarray([f[1] for f in order]), frame_idx=np.asarray([f[0] for f in order], dtype=np.int64),
        ids=ids, xy=xy, camera=camera, R_cb=R_cb, lever_arm=lever, meta=meta, source=str(path),
    )  # fmt: skip
    imu_arr = np.asarray(imu_v, dtype=np.float64)
    seq_ = Sequence(name=name, t=np.asarray(imu_t), gyro=imu_arr[:, 0:3], accel=imu_arr[:, 3:6], gravity=EUROC_GRAVITY,
                    cam_t=tracks.t.copy(), camera=camera, R_cb=R_cb, lever_arm=lever)  # fmt: skip
    seq_.notes.extend(notes)
    seq_.notes.append(
        f"EqVIO feature tracks: {len(tracks)} frames, {len(tracks.landmark_ids())} tracks, "
        f"{tracks.n_observations} observations in normalized undistorted cam0 coordinates"
    )
    if camera is not None:
        seq_.notes.append(f"image size not in the file; EuRoC cam0 {EUROC_CAM0_SIZE[0]}x{EUROC_CAM0_SIZE[1]} assumed")
    if R_cb is None:
        seq_.notes.append("no T_ci_* camera extrinsics in the file")
    return seq_, tracks


def load_shared_eqvio(*, root: str | Path | None = None, truth: bool = True) -> tuple[Sequence, FeatureTracks]:
    """The shared EqVIO file, with EuRoC V1_01 ground truth over its window when ``truth``.

    The ground truth is ``euroc_imu_groundtruth/.../V1_01_easy.csv`` (EuRoC format, 20 Hz,
    stamped at the frame times), clipped to the IMU span.
    """
    seq, tracks = read_eqvio(data_root(root) / SHARED_EQVIO)
    if truth:
        gt = read_groundtruth(data_root(root) / SHARED_EQVIO_TRUTH)
        m = (gt.t >= seq.t[0] - 1e-6) & (gt.t <= seq.t[-1] + 1e-6)
        seq.truth = GroundTruth(
            t=gt.t[m], p=gt.p[m], q_wxyz=gt.q_wxyz[m],
            v=None if gt.v is None else gt.v[m], bg=None if gt.bg is None else gt.bg[m],
            ba=None if gt.ba is None else gt.ba[m], source=gt.source,
        )  # fmt: skip
        seq.notes.append(f"ground truth: {len(seq.truth)} poses of {gt.source} inside the IMU span")
    return seq, tracks
