"""ROS-free PyBullet track world, Gymnasium env, demonstrators and the toy-Minecraft grid world.

May import numpy, pybullet and gymnasium only — never rclpy, never torch.
"""
