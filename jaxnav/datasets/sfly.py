"""Reader for the sFly / ETH MAV benchmark sequence 1LoopDown (Lee et al., ICARCV 2010).

The two text files (``imu_1loopDown.txt``, ``vicon_1loopDown.txt``) share one 200 Hz time
base.  Columns, from the files' own headers:

* IMU: ``t [s], acc x y z [m/s²] (body), rate x y z [rad/s] (body), roll pitch yaw [rad]``
  (the header says degrees; the values are radians).  At rest the accelerometer reads about
  ``(0, 0, −10)``: the body z axis points down.
* Vicon: ``t [s], x y z [m] (inertial), roll pitch yaw [rad] (inertial), body rates [rad/s]``;
  the height z is positive (1.1-1.8 m), so the Vicon frame's z points up.

The reader returns the data as recorded; the ground-truth attitude is the Vicon roll, pitch
and yaw taken as z-y-x Euler angles of the Vicon body frame.  The rotation between the IMU
and the Vicon body frame and any time offset are **not** established here (the later
real-data work derives them); the ``Sequence.notes`` say so.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxnav.datasets._table import DataError, read_table
from jaxnav.datasets.paths import data_root
from jaxnav.rotations import dcm_to_quat_wxyz, euler_zyx_to_dcm
from jaxnav.types import GroundTruth, Sequence

SHARED_SFLY = Path("sfly_mav_1LoopDown") / "inkyusa_SE3_TRJ_plot" / "data" / "sfly"


def read_sfly(folder: str | Path | None = None, *, drop_bad_rows: bool = False) -> Sequence:
    """Read 1LoopDown from ``folder`` (default: the shared copy) into a :class:`Sequence`."""
    folder = Path(folder) if folder is not None else data_root() / SHARED_SFLY
    imu = read_table(folder / "imu_1loopDown.txt", columns=10, delimiter=None,
                     drop_bad_rows=drop_bad_rows, what="sFly IMU")  # fmt: skip
    vic = read_table(folder / "vicon_1loopDown.txt", columns=10, delimiter=None,
                     drop_bad_rows=drop_bad_rows, what="sFly Vicon")  # fmt: skip
    if imu.time.shape != vic.time.shape or not np.allclose(imu.time, vic.time, atol=1e-6, rtol=0):
        raise DataError(f"sFly: {imu.path} and {vic.path} must share one time base")
    rpy = vic.values[:, 3:6]
    C = euler_zyx_to_dcm(rpy[:, 0], rpy[:, 1], rpy[:, 2])
    truth = GroundTruth(t=vic.time, p=vic.values[:, 0:3], q_wxyz=np.asarray(dcm_to_quat_wxyz(C)),
                        source=str(vic.path))  # fmt: skip
    seq = Sequence(
        name="1LoopDown", t=imu.time, gyro=imu.values[:, 3:6], accel=imu.values[:, 0:3],
        truth=truth,
    )  # fmt: skip
    seq.notes.append(
        "sFly 1LoopDown: IMU body frame is z-down; Vicon frame z-up; IMU-to-Vicon-body "
        "rotation and time offset not yet estimated"
    )
    return seq
