"""Coached recordings (``nac-loop coach``: each step record says who acted): what nac-train reads of
them."""
from __future__ import annotations

import numpy as np

from nac_ros.bags.reader import DemoDataset

# What of a coached bag (nac-loop coach: step records say who acted) becomes demonstrations: every step,
# the person's and the policy's alike (NAC learns from imperfect data), or the person's takeovers only
# (HG-DAgger, Kelly et al. 2019, trains on the expert's takeovers). Bags nobody coached are all person.
TAKEOVERS = ("all", "person")


def coaching_summary(data: DemoDataset) -> str | None:
    """One line on a coached recording's takeovers; None for a bag nobody coached."""
    coached = [ep.takeovers for ep in data.episodes if getattr(ep, "takeovers", None) is not None]
    if not coached:
        return None
    person = np.concatenate(coached)
    takeovers = sum(int(np.sum(t[1:] & ~t[:-1]) + t[0]) for t in coached if len(t))
    return (f"coached: the person drove {int(person.sum())} of {len(person)} steps in {takeovers} takeovers, the "
            f"policy the rest")


def takeover_demonstrations(data: DemoDataset, takeovers: str) -> DemoDataset:
    """The demonstrations ``--takeovers`` names (``TAKEOVERS``): ``data`` itself for "all"; for "person"
    each coached episode cut to the runs of steps the person drove."""
    if takeovers not in TAKEOVERS:
        raise ValueError(f"--takeovers must be one of {', '.join(TAKEOVERS)}, got {takeovers!r}")
    if takeovers == "all" or coaching_summary(data) is None:
        return data
    pieces = []
    for ep in data.episodes:
        keep = getattr(ep, "takeovers", None)
        pieces += [ep] if keep is None else ep.pieces(keep)
    if not pieces:
        raise ValueError("--takeovers person: the person drove no step of these bags")
    kept = DemoDataset(pieces, data.obs_mode, data.obs_shape, data.obs_dtype, data.reward, data.track_description,
                       list(data.sources), dict(data.dropped))
    kept.returns = data.returns  # the demonstrations' return stays the recorded episodes'
    return kept
