"""ROS message types for bags: the standard ones of rosbags' stores plus the recorded system's
non-standard types shipped with vanav (``vanav/data/msgs``)."""

from __future__ import annotations

import functools
from pathlib import Path

from rosbags.typesys import Stores, get_types_from_msg, get_typestore

__all__ = ["typestore", "CUSTOM_TYPES"]

_MSG_DIR = Path(__file__).resolve().parent.parent / "data" / "msgs"

CUSTOM_TYPES = (
    "waterlinked_a50_ros_driver/msg/DVLBeam",
    "waterlinked_a50_ros_driver/msg/DVL",
    "sbg_driver/msg/SbgEkfStatus",
    "sbg_driver/msg/SbgEkfNav",
    "sbg_driver/msg/SbgEkfEuler",
    "apriltag_ros/msg/AprilTagDetection",
    "apriltag_ros/msg/AprilTagDetectionArray",
    "apriltag_msgs/msg/Point",
    "apriltag_msgs/msg/AprilTagDetection",
    "apriltag_msgs/msg/AprilTagDetectionArray",
    "dvl_msgs/msg/DVLBeam",
    "dvl_msgs/msg/DVL",
    "marine_acoustic_msgs/msg/Dvl",
)


@functools.lru_cache(maxsize=None)
def typestore(ros: int = 2):
    """A type store (ROS1 Noetic or ROS2 Humble) with vanav's custom types registered."""
    store = get_typestore(Stores.ROS1_NOETIC if ros == 1 else Stores.ROS2_HUMBLE)
    types = {}
    for name in CUSTOM_TYPES:
        pkg, _, msg = name.split("/")
        text = (_MSG_DIR / pkg / "msg" / f"{msg}.msg").read_text()
        types.update(get_types_from_msg(text, name))
    if "tf2_msgs/msg/TFMessage" not in store.types:  # the ROS1 store lacks it; /tf in Odometry outputs
        types.update(get_types_from_msg("geometry_msgs/TransformStamped[] transforms\n", "tf2_msgs/msg/TFMessage"))
    store.register(types)
    return store
