"""Learning: networks, replay, one loss per method, targets, the learner (pretrain → finetune),
evaluation, checkpoints and the acting-side policy. Imports sim, torch and numpy only — never rclpy,
bags, experiments, nodes or cli (docs/ARCHITECTURE.md)."""
