"""MCAP bags in the rosbag2 layout: record, replay offline, play into a graph (``rs-bag``).

Importing this package loads no ROS module; rclpy is imported only by live recording and
play, so offline tools start fast and run without a ROS graph.
"""
