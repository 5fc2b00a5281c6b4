"""Reading (and, for the simulator, writing) robot bags with no ROS installed.

- :func:`open_bag` opens a bare ``.mcap`` file, a rosbag2 folder (mcap or sqlite3) or ROS 1
  ``.bag`` files through rosbags' ``AnyReader`` and yields deserialised messages in time order.
- :func:`bag_info` summarises a bag like ``ros2 bag info``.
- :mod:`ctl_data.bags.decode` turns messages into numpy arrays.
"""

from ctl_data.bags.reader import Bag, BagInfo, TopicInfo, bag_info, open_bag

__all__ = ["Bag", "BagInfo", "TopicInfo", "bag_info", "open_bag"]
