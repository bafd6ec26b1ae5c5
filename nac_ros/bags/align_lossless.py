"""The lossless alignment rule: episodes from ``episode/step`` records (nac_ros/bags/reader.py's
docstring, "Lossless"). Records are sorted, repeats dropped, records whose observation before or
after the step is not in the bag dropped and counted by reason (``DROP_*``), and the rest split into
runs that follow each other, one partial or whole episode each."""
from __future__ import annotations

from nac_ros.bags.bagfile import BagError
from nac_ros.bags.episodes import ReadContext, bag_episode
from sim import actions
from sim.episode import Episode

# Why a step record was dropped (DemoDataset.dropped counts them): its observation before or after the
# step is not in the bag. A real recording starts and ends mid-step, and best-effort images get lost.
DROP_START = "the bag starts after its observation"
DROP_END = "the bag ends before its next observation"
DROP_LOST = "its observation was lost mid-bag"


def lossless_episodes(ctx: ReadContext, records: list[dict]) -> list[Episode]:
    """Episodes from ``episode/step`` records. A recording that starts or stops mid-episode gives a
    partial episode (ended truncated unless its last step terminated); a gap in the records (a lost
    message, or a record dropped because its observation is missing) splits an episode into two such
    segments."""
    try:
        records = sorted(records, key=lambda r: (int(r["episode"]), int(r["step"]), int(r["obs_stamp_ns"])))
        records = _observed(ctx, _without_repeats(records))
    except KeyError as exc:
        raise BagError(f"{ctx.path}: an episode/step record lacks field {exc}") from exc
    except (TypeError, ValueError) as exc:
        raise BagError(f"{ctx.path}: episode/step records lack episode/step indices or stamps: {exc}") from exc
    return [_lossless_episode(ctx, steps) for steps in _segments(records)]


def _without_repeats(records: list[dict]) -> list[dict]:
    """Sorted records without the same record twice (recorded from two sources)."""
    kept: list[dict] = []
    for r in records:
        prev = kept[-1] if kept else None
        if (prev is not None and int(prev["episode"]) == int(r["episode"])
                and int(r["step"]) == int(prev["step"]) and int(r["obs_stamp_ns"]) == int(prev["obs_stamp_ns"])):
            continue
        kept.append(r)
    return kept


def _observed(ctx: ReadContext, records: list[dict]) -> list[dict]:
    """The records whose observations before and after the step are in the bag; the others are
    counted in ``ctx.dropped`` by reason."""
    kept = []
    for i, r in enumerate(records):
        if not ctx.has_observation(int(r["obs_stamp_ns"]), after_step=False):
            ctx.dropped[DROP_START if i == 0 else DROP_LOST] += 1
        elif not ctx.has_observation(int(r["next_obs_stamp_ns"]), after_step=True):
            ctx.dropped[DROP_END if i == len(records) - 1 else DROP_LOST] += 1
        else:
            kept.append(r)
    return kept


def _segments(records: list[dict]) -> list[list[dict]]:
    """Runs of records that follow each other: same episode, next step, from the previous step's next
    observation."""
    segments: list[list[dict]] = []
    for r in records:
        prev = segments[-1][-1] if segments else None
        continues = (prev is not None and int(prev["episode"]) == int(r["episode"])
                     and int(r["step"]) == int(prev["step"]) + 1
                     and int(r["obs_stamp_ns"]) == int(prev["next_obs_stamp_ns"]))
        if continues:
            segments[-1].append(r)
        else:
            segments.append([r])
    return segments


def _lossless_episode(ctx: ReadContext, steps: list[dict]) -> Episode:
    obs, acts, rews, mus = [], [], [], []
    try:
        first = steps[0]
        setpoint = 0.0 if int(first["step"]) == 0 else setpoint_before(first)
        obs.append(ctx.observation(int(first["obs_stamp_ns"]), setpoint))
        for r in steps:
            a = int(r["action"])
            if not 0 <= a < actions.NUM_ACTIONS:
                raise BagError(f"{ctx.path}: episode {r['episode']} step {r['step']}: action {a} is not 0..8")
            setpoint = actions.clamp_speed_setpoint(r["linear_x"])
            obs.append(ctx.observation(int(r["next_obs_stamp_ns"]), setpoint))
            acts.append(a)
            rews.append(float(r["reward"]) if ctx.reward == "bag" else
                        ctx.recomputed_reward(int(r["next_obs_stamp_ns"]), float(r.get("damage", 0.0))))
            mus.append(float(r.get("behaviour_prob", float("nan"))))
    except KeyError as exc:
        raise BagError(f"{ctx.path}: an episode/step record lacks field {exc}") from exc
    except (TypeError, ValueError) as exc:
        raise BagError(f"{ctx.path}: a malformed episode/step record: {exc}") from exc
    if ctx.obs == "pixels":  # each frame belongs to one episode: another may not take it again
        for r in steps:
            ctx.images.pop(int(r["obs_stamp_ns"]), None)
        ctx.images.pop(int(steps[-1]["next_obs_stamp_ns"]), None)
    terminated = bool(steps[-1].get("terminated", False))
    stamps = [int(steps[0]["obs_stamp_ns"])] + [int(r["next_obs_stamp_ns"]) for r in steps]
    return bag_episode(ctx, obs, acts, rews, mus, terminated, not terminated, stamps, steps)


def setpoint_before(record: dict) -> float:
    """The speed set-point in force before a step, from the step's own command (for a recording that
    starts mid-episode, where the command before it is not in the bag): exact except at the clamps."""
    _, throttle = actions.decompose(int(record["action"]))
    before = float(record["linear_x"]) - (1 - throttle) * actions.SPEED_STEP  # throttle 0 = +1 step, 2 = -1
    return actions.clamp_speed_setpoint(before)
