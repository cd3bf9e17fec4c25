"""Readers of real data into the common :class:`~jaxnav.types.Sequence`."""

from jaxnav.datasets._table import DataError, read_table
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
from jaxnav.datasets.sfly import read_sfly

__all__ = [
    "EUROC_GRAVITY",
    "SHARED_EUROC",
    "DataError",
    "data_root",
    "load_shared_euroc",
    "read_camera_times",
    "read_euroc_asl",
    "read_euroc_camera_yaml",
    "read_euroc_groundtruth",
    "read_euroc_imu",
    "read_euroc_imu_yaml",
    "read_groundtruth",
    "read_openvins_groundtruth",
    "read_sfly",
    "read_table",
]
