"""nac_ros: Normalized Actor-Critic from imperfect demonstrations (Gao et al., ICML 2018).

Layers (docs/ARCHITECTURE.md), imported one way: ``sim`` → ``learning`` / ``bags`` → ``experiments``
→ ``nodes`` (the only rclpy) → ``cli`` (imported by nothing).
"""
__version__ = "0.1.0"
