"""A recording in other tools' formats: ROS 2 bags (``rosbag2``) and CSV tables (``table``), for
``razor-export``."""
