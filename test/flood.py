"""A real ROS 2 publisher process that floods a node with camera frames and odometry as fast as it can
(no pacing): the test for Ctrl-C at an arbitrary moment needs the subscriber busy taking messages when the
signal lands. Runs until killed; prints ``flooding`` once its first message is out."""
import numpy as np
import rclpy
from nav_msgs.msg import Odometry
from sensor_msgs.msg import Image

from nac_ros.bags import topics
from nac_ros.nodes.qos import profile

rclpy.init()
node = rclpy.create_node("flood")
images = node.create_publisher(Image, topics.IMAGE.name, profile(topics.IMAGE))
odom = node.create_publisher(Odometry, topics.ODOM.name, profile(topics.ODOM))
frame = Image(height=84, width=84, encoding="rgb8", step=84 * 3,
              data=np.random.default_rng(0).integers(0, 256, 84 * 84 * 3, dtype=np.uint8).tobytes())
first = True
try:
    while rclpy.ok():
        images.publish(frame)
        odom.publish(Odometry())
        if first:
            print("flooding", flush=True)
            first = False
except (KeyboardInterrupt, Exception):
    pass
