"""ROS1 / ROS2 (sqlite3, MCAP) bags in and out, through rosbags (no ROS installation needed).

Reading maps the recorded system's topics (``[topics]`` of the suite) onto a
:class:`~vanav.dataset.Dataset`: header stamps, not receive times, are the measurement times;
duplicate and out-of-order messages are dropped per topic and reported. The RTK INS
(``sbg_driver``) becomes the ``truth`` and ``rtk`` streams, its latitude and longitude mapped to
NED with eqs. (6)-(9) about ``[site] origin_*``. Writing produces exactly those topics and types
from a Dataset (the simulator's missions), and estimates as ``nav_msgs/Odometry``.
"""

from vanav.io.bagread import BEAM_TOLERANCE_M_S, read_bag
from vanav.io.bagwrite import BAG_FORMATS, bag_path, write_bag, write_odometry
from vanav.models.dvl import A50_BEAMS

__all__ = ["read_bag", "write_bag", "write_odometry", "bag_path", "BAG_FORMATS", "A50_BEAMS", "BEAM_TOLERANCE_M_S"]
