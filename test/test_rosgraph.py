"""test/rosgraph.py's ROS domain allocator: every test process gets a domain nobody else holds."""
import subprocess
import sys

import rosgraph
from rosgraph import DOMAIN_IDS, ROOT, lease_domain, ros_env

HOLD = """
import sys; sys.path.insert(0, sys.argv[1])
from pathlib import Path
import rosgraph
rosgraph.LOCK_DIR = Path(sys.argv[2])
lease = rosgraph.lease_domain(); print(lease.domain_id, flush=True); sys.stdin.read()
"""


def test_domains_are_valid_and_skip_the_default_and_the_makefiles():
    assert 0 not in DOMAIN_IDS and 42 not in DOMAIN_IDS
    assert all(0 < d <= 101 for d in DOMAIN_IDS)


def test_a_held_domain_is_never_handed_out_again_until_released(tmp_path, monkeypatch, ros_domain):
    # In a lock folder of its own: taking every domain of /tmp would starve the sessions running beside.
    monkeypatch.setattr(rosgraph, "LOCK_DIR", tmp_path)
    monkeypatch.setattr(rosgraph, "processes_on_domain", lambda domain: [])  # the lock files alone here
    holders = [subprocess.Popen([sys.executable, "-c", HOLD, str(ROOT / "test"), str(tmp_path)],
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True) for _ in range(3)]
    try:
        held = {int(h.stdout.readline()) for h in holders}  # other processes (sessions, a benchmark) hold these
        assert len(held) == 3
        leases = [lease_domain() for _ in range(len(DOMAIN_IDS) - 3)]  # every other domain
        mine = {lease.domain_id for lease in leases}
        assert len(mine) == len(leases) and not mine & held
        try:
            lease_domain()
            raise AssertionError("a domain was handed out twice")
        except RuntimeError as exc:
            assert "no free ROS domain id" in str(exc)
        freed = leases.pop()
        freed.release()  # a released domain is free again
        assert lease_domain().domain_id == freed.domain_id
        for lease in leases:
            lease.release()
    finally:
        for h in holders:
            h.stdin.close()
            h.wait(30)
    # a domain whose holder exited is free again
    assert held <= {lease_domain().domain_id for _ in range(len(DOMAIN_IDS))}
    assert ros_env()["ROS_DOMAIN_ID"] == str(ros_domain) == str(rosgraph.current_domain())


def test_a_domain_with_a_live_process_on_it_is_skipped_and_reaped(tmp_path, monkeypatch):
    """A node a finished test failed to stop still talks on its domain: lease_domain passes over it, and
    reap_domain (the fixture's teardown) kills it."""
    # Two domains nobody else uses (leased for real: a suite running beside this one may be on any other,
    # and reap_domain would kill its processes), then the scenario on a lock dir of its own.
    real = [lease_domain(), lease_domain()]
    request_cleanup = [lease.release for lease in real]
    domain, other = real[0].domain_id, real[1].domain_id
    monkeypatch.setattr(rosgraph, "LOCK_DIR", tmp_path)
    monkeypatch.setattr(rosgraph, "DOMAIN_IDS", [other, domain])
    straggler = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"],
                                 env={"ROS_DOMAIN_ID": str(domain), "PATH": "/usr/bin:/bin"})
    try:
        rosgraph.wait_for(lambda: rosgraph.processes_on_domain(domain), 30, "the straggler's environment")
        monkeypatch.setattr(rosgraph, "_next_start", 1)
        lease = lease_domain()
        assert lease.domain_id == other  # passed over the straggler's domain
        lease.release()
        assert rosgraph.reap_domain(domain, grace_s=0.5) == [f"{sys.executable} -c import time; time.sleep(120)"]
        assert straggler.wait(10) == -9
    finally:
        straggler.kill()
        straggler.wait()
    monkeypatch.setattr(rosgraph, "_next_start", 1)
    lease = lease_domain()
    assert lease.domain_id == domain  # free again once its process is gone
    lease.release()
    for release in request_cleanup:
        release()
