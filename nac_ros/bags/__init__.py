"""Bags: the wire schema (topics, step records), the rosbag2 writer and reader (rosbags), image
conversion and demonstration recording. Imports sim, numpy, rosbags and OpenCV only — never rclpy or
torch (docs/ARCHITECTURE.md)."""
