"""Fixtures shared by the test modules."""
import warnings

import pytest


@pytest.fixture(scope="module")
def state_policy(tmp_path_factory):
    """An untrained MLP state policy (policy.pt). Sampling π_Q it drives erratically, which is all the
    tests of the loop's plumbing need."""
    from nac_ros.learning.config import LearnerConfig
    from nac_ros.learning.learner import Learner
    from nac_ros.learning.policy import save_policy
    from sim.env import TrackEnv

    path = tmp_path_factory.mktemp("policy") / "policy.pt"
    env = TrackEnv(obs_mode="state")
    cfg = LearnerConfig(method="nac", network="mlp", frame_stack=1, progress=False, tensorboard=False)
    learner = Learner(cfg, env.observation_space, 9)
    save_policy(path, learner.q_net, learner.net_kwargs, cfg)
    env.close()
    return path


@pytest.fixture(autouse=True)
def ros_domain():
    """Every test's node processes get a ROS domain of their own, locked for the test's duration
    (test/rosgraph.py: lease_domain), so runs side by side never see each other's nodes."""
    import rosgraph

    lease = rosgraph.lease_domain()
    rosgraph._current = lease
    try:
        yield lease.domain_id
    finally:
        rosgraph._current = None
        # A node the test did not stop would go on publishing into whichever test leases the domain next
        # (lease_domain skips a domain in use, but a straggler can also start late): reap it, and say so.
        left = rosgraph.reap_domain(lease.domain_id)
        lease.release()
        if left:
            warnings.warn(f"the test left {len(left)} process(es) on ROS domain {lease.domain_id}, killed: {left}")
