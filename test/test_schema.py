"""Step records and the track description are untrusted JSON: parsed with limits and checked field by
field (nac_ros/bags/schema.py), so every reader refuses the same things the same way."""
import json

import pytest

from nac_ros.bags.schema import MAX_RECORD_BYTES, RecordError, parse_json, parse_step_record

GOOD = {"episode": 2, "step": 7, "obs_stamp_ns": 1_400_000_000, "next_obs_stamp_ns": 1_600_000_000, "action": 4,
        "linear_x": 1.5, "angular_z": 0.0, "reward": -10.0, "damage": 1.0, "terminated": True, "truncated": False,
        "termination_reason": "crash", "behaviour_prob": 0.9}


def test_a_well_formed_record_passes_with_its_extra_fields():
    record = parse_step_record(json.dumps(GOOD | {"reward_terms": {"speed": 1.5}}))
    assert record["action"] == 4 and record["reward_terms"] == {"speed": 1.5}


@pytest.mark.parametrize("text, why", [
    ('{"next_obs_stamp_ns": Infinity}', "Infinity is not a JSON number"),
    ('{"reward": NaN}', "NaN is not a JSON number"),
    ('{"reward": 1e400}', "does not fit a float"),
    ("[" * 5000, "nested too deeply"),
    ("{" * (MAX_RECORD_BYTES + 1), "bytes, more than"),
    ("{not json", "is not JSON"),
    ('"a string"', "a step record is a JSON object"),
    (json.dumps({k: v for k, v in GOOD.items() if k != "action"}), "lacks field 'action'"),
    (json.dumps(GOOD | {"action": 3.7}), "'action' must be an integer"),
    (json.dumps(GOOD | {"action": 9}), "'action' must be in 0..8"),
    (json.dumps(GOOD | {"action": True}), "'action' must be an integer"),
    (json.dumps(GOOD | {"episode": -1}), "'episode' must be in"),
    (json.dumps(GOOD | {"next_obs_stamp_ns": 2**64}), "'next_obs_stamp_ns' must be in"),
    (json.dumps(GOOD | {"reward": 1e30}), "'reward' must be a number within"),
    (json.dumps(GOOD | {"reward": "1"}), "'reward' must be a number"),
    (json.dumps(GOOD | {"terminated": 1}), "'terminated' must be true or false"),
    (json.dumps(GOOD | {"behaviour_prob": 0.0}), "'behaviour_prob' must be in (0, 1]"),
])
def test_hostile_records_are_refused_naming_the_problem(text, why):
    with pytest.raises(RecordError) as err:
        parse_step_record(text)
    assert why in str(err.value)


def test_parse_json_names_what_it_parsed():
    with pytest.raises(RecordError, match=r"^track/description: nested too deeply"):
        parse_json("[" * 100_000, "track/description", 1 << 20)


@pytest.mark.parametrize("text, why", [
    (json.dumps(GOOD | {"episode": 0}).replace('"episode": 0', '"episode": ' + "7" * 5000),
     "integer 777777777777777777777777... (5000 characters) has 5000 digits, more than the 20 allowed"),
    (json.dumps(GOOD | {"extra": 0}).replace('"extra": 0', '"extra": -' + "1" * 400), "has 400 digits"),
    (json.dumps(GOOD | {"step": 10**20}), "has 21 digits, more than the 20 allowed"),
    (json.dumps(GOOD | {"reward_terms": {"speed": 0}}).replace('"speed": 0', '"speed": ' + "9" * 4301), "4301 digits"),
])
def test_an_integer_of_too_many_digits_is_refused_in_one_short_line(text, why):
    """Item 5: a 5000-digit integer raised json's own ValueError ("Exceeds the limit (4300 digits)"),
    which parse_json let through and which killed policy_node and cockpit_node."""
    with pytest.raises(RecordError) as err:
        parse_step_record(text)
    assert why in str(err.value) and len(str(err.value)) < 200


def test_twenty_digit_integers_and_bytes_that_are_no_text():
    assert parse_json('{"seed": 18446744073709551615, "n": -99999999999999999999}', "x") == \
        {"seed": 2**64 - 1, "n": -(10**20 - 1)}
    with pytest.raises(RecordError, match=r"^x is not JSON text: invalid start byte at byte 0$"):
        parse_json(b"\x80{}", "x")


def test_a_well_formed_record_takes_the_fast_path(monkeypatch):
    """The checked parse (a Python call per number) is only for what the C scanner's parse refuses: a
    record is parsed 5 times a second by every node, so its usual path must stay json's own speed."""
    from nac_ros.bags import schema

    def slow(text):
        raise AssertionError("the checked parse ran on a well-formed record")

    monkeypatch.setattr(schema, "_bounded_int", slow)
    monkeypatch.setattr(schema, "_finite_float", slow)
    assert parse_step_record(json.dumps(GOOD | {"big": 10**19, "small": -(10**19)}))["big"] == 10**19


@pytest.mark.parametrize("values, why", [
    ((1e308, 0, 0, 0, 0, 1, 0), "position (1e+308, 0) is not within ±10000 m"),
    ((float("nan"), 0, 0, 0, 0, 1, 0), "position (nan, 0)"),
    ((0, -float("inf"), 0, 0, 0, 1, 0), "position (0, -inf)"),
    ((0, 0, 0, 0, 0, 1, 1e308), "speed 1e+308 m/s"),
    ((0, 0, 0, 0, 0, 1, 0, float("nan")), "yaw rate nan rad/s"),
    ((0, 0, 0, 0, 0, 2, 0), "orientation (0, 0, 0, 2) is not a unit quaternion"),
    ((0, 0, 1e308, 1e308, 0, 1, 0), "is not a unit quaternion"),
    ((0, 0, 0, 0, 0, 0, 0), "is not a unit quaternion"),
])
def test_odometry_outside_physical_bounds_is_refused(values, why):
    """Item 6: odometry at 1e308 was acted on (policy_node) and sent to the page (cockpit_node)."""
    from nac_ros.bags.schema import odometry_pose

    with pytest.raises(RecordError) as err:
        odometry_pose(*values)
    assert why in str(err.value)


def test_odometry_within_bounds_gives_the_pose():
    import math

    from nac_ros.bags.schema import odometry_pose

    s = math.sin(0.25)
    assert odometry_pose(3.0, -5.4, 0.0, 0.0, s, math.cos(0.25), 1.5, 0.2) == pytest.approx((3.0, -5.4, 0.5, 1.5))
    assert odometry_pose(0, 0, 0, 0, 0, 1.004, 0)[2] == 0.0  # within tf2's normalisation tolerance


@pytest.mark.parametrize("field", ["episode", "action", "reward", "terminated", "behaviour_prob", "mistake"])
def test_a_refused_field_is_shown_short_whatever_it_holds(field):
    """Found by the fuzzing (test_fuzz_messages.py): a field holding a 60 KB array was echoed whole."""
    with pytest.raises(RecordError) as err:
        parse_step_record(json.dumps(GOOD | {field: [1.5] * 12_000}))
    assert f"'{field}'" in str(err.value) and "(60000 characters)" in str(err.value) and len(str(err.value)) < 200
