"""Thin rclpy adapters around the sim and the learning core — the only place rclpy is imported."""
