"""Experiments: the paper's experiments as grids of runs, the grid-world experiment, reports and
figures. Imports learning, bags and sim — never rclpy, nodes or cli (docs/ARCHITECTURE.md)."""
