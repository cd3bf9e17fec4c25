"""Readers of real data into the common :class:`~jaxnav.types.Sequence`."""

from jaxnav.datasets._table import DataError, read_table
from jaxnav.datasets.eqvio import FeatureTracks, load_shared_eqvio, read_eqvio
from jaxnav.datasets.euroc import (
    EUROC_GRAVITY,
    SHARED_EUROC,
    load_shared_euroc,
    read_camera_times,
    read_euroc_asl,
    read_euroc_camera_yaml,
    read_euroc_groundtruth,
    read_euroc_imu,
    read_euroc_imu_yaml,
    read_groundtruth,
    read_openvins_groundtruth,
)
from jaxnav.datasets.paths import data_root
from jaxnav.datasets.sfly import SflyAlignment, body_rates_from_attitude, read_sfly, sfly_alignment
from jaxnav.datasets.tum import read_tum
from jaxnav.datasets.tumvi import (
    SHARED_TUMVI,
    TUMVI_GRAVITY,
    KalibrCamera,
    find_gaps,
    load_shared_tumvi,
    read_kalibr_camchain,
    read_kalibr_imu,
    read_tumvi,
    read_tumvi_groundtruth,
)

__all__ = [
    "EUROC_GRAVITY",
    "SHARED_EUROC",
    "SHARED_TUMVI",
    "TUMVI_GRAVITY",
    "DataError",
    "FeatureTracks",
    "KalibrCamera",
    "SflyAlignment",
    "body_rates_from_attitude",
    "data_root",
    "find_gaps",
    "load_shared_eqvio",
    "load_shared_euroc",
    "load_shared_tumvi",
    "read_camera_times",
    "read_euroc_asl",
    "read_euroc_camera_yaml",
    "read_euroc_groundtruth",
    "read_euroc_imu",
    "read_eqvio",
    "read_euroc_imu_yaml",
    "read_groundtruth",
    "read_kalibr_camchain",
    "read_kalibr_imu",
    "read_openvins_groundtruth",
    "read_sfly",
    "read_table",
    "read_tum",
    "read_tumvi",
    "read_tumvi_groundtruth",
    "sfly_alignment",
]
