"""Log reading: containers (ROS 1 bag, ROS 2 bag folders, MCAP), PointCloud2 and pose decoding,
topic roles. Only this package knows input formats."""

from sgpr_logs.reader.containers import TopicInfo
from sgpr_logs.reader.log import Log, ReadOptions, open_log
from sgpr_logs.reader.log_info import LogInfo
from sgpr_logs.reader.topic_roles import TopicRoles

__all__ = ["Log", "LogInfo", "ReadOptions", "TopicInfo", "TopicRoles", "open_log"]
