"""LaserScan messages of ROS1 and ROS2, built with rosbags' type stores as a recorder would, for
tests that write bags without :func:`vilma_opt.io.bag.write_bag_capture`."""

from __future__ import annotations

import numpy as np
from rosbags.typesys import Stores, get_typestore

ROS1 = get_typestore(Stores.ROS1_NOETIC)
ROS2 = get_typestore(Stores.ROS2_HUMBLE)
SCAN = "sensor_msgs/msg/LaserScan"


def scan(
    store,
    stamp_ns,
    ranges,
    *,
    angle_min=-1.0,
    angle_increment=0.01,
    time_increment=1e-5,
    scan_time=0.0,
    range_min=0.05,
    range_max=50.0,
    intensities=(),
    seq=0,
):
    """A LaserScan message object of ``store``."""
    t = store.types
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    stamp = t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)
    header_type = t["std_msgs/msg/Header"]
    header = (
        header_type(seq=seq, stamp=stamp, frame_id="laser")
        if store is ROS1
        else header_type(stamp=stamp, frame_id="laser")
    )
    ranges = np.asarray(ranges, dtype=np.float32)
    return t[SCAN](
        header=header,
        angle_min=angle_min,
        angle_max=angle_min + (len(ranges) - 1) * angle_increment,
        angle_increment=angle_increment,
        time_increment=time_increment,
        scan_time=scan_time,
        range_min=range_min,
        range_max=range_max,
        ranges=ranges,
        intensities=np.asarray(intensities, dtype=np.float32),
    )
