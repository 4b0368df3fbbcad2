"""rosbag2-compatible MCAP bags, without rosbag2.

A bag is a folder ``<name>/`` holding ``<name>_0.mcap`` and ``metadata.yaml`` (rosbag2 format v9),
exactly what ``ros2 bag record -s mcap`` writes on Jazzy: profile ``ros2``, ``ros2msg`` schemas with
the full concatenated definition, ``cdr`` messages, and per-channel ``offered_qos_profiles`` and
``topic_type_hash``. So ``ros2 bag play``/``info``, ``rosbags`` and ``mcap_ros2`` read what we write,
and we read what they write. Demonstration episodes use the same format.
"""

from .reader import BagError, BagReader, BagMessage, TopicInfo, reindex
from .writer import BagWriter

__all__ = ["BagError", "BagReader", "BagMessage", "BagWriter", "TopicInfo", "reindex"]
