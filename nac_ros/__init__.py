"""nac_ros: Normalized Actor-Critic from imperfect demonstrations (Gao et al., ICML 2018).

The learning core (this package minus ``nac_ros/nodes``) never imports rclpy.
"""
__version__ = "0.1.0"
