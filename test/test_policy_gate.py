"""policy_node's ObservationGate: one command per lock-step observation, whatever the arrival order."""
from nac_ros.nodes.policy_node import ObservationGate

MS = 1_000_000


def acted(gate, now=0):
    return [(stamp, starts) for stamp, _, starts in gate.ready(now)]


def test_without_records_every_new_stamp_is_acted_on_once():
    g = ObservationGate()
    g.offer(100, "a", 0)
    g.offer(100, "a", 0)  # republished while idle
    assert acted(g) == [(100, False)]
    g.offer(100, "a", 1)
    g.offer(50, "old", 1)
    assert acted(g) == []


def test_image_before_its_record_waits_for_it():
    g = ObservationGate()
    g.record(200, ended=False)  # records have been seen: gating is on
    g.offer(200, "s1", 0)
    assert acted(g) == [(200, False)]
    g.offer(400, "s2", 0)
    assert acted(g) == []  # unexplained yet
    g.record(400, ended=False)
    assert acted(g) == [(400, False)]


def test_final_observation_is_skipped_and_the_next_starts_an_episode_in_either_order():
    for record_first in (True, False):
        g = ObservationGate()
        g.record(200, ended=False)
        g.offer(200, "s", 0)
        acted(g)
        if record_first:
            g.record(400, ended=True)
        g.offer(400, "final", 0)
        g.offer(600, "reset", 0)
        if not record_first:
            assert acted(g) == []
            g.record(400, ended=True)
        assert acted(g) == [(600, True)]


def test_unexplained_observation_is_acted_on_after_the_timeout():
    g = ObservationGate(timeout_ns=500 * MS)
    g.record(200, ended=False)
    g.offer(800, "x", 0)
    assert acted(g, now=100 * MS) == []
    assert acted(g, now=600 * MS) == [(800, False)]
