"""parse_json's fast path (json's C scanner makes the floats, then one check that all are finite) returns
what the checked parse (a finite-float hook on every number) returns, and refuses what it refuses with
the checked parse's message, wherever the bad number sits."""
import json
from pathlib import Path

import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from nac_ros.bags.schema import RecordError, _bounded_int, _finite_float, _no_constant, parse_json, parse_step_record

BUNDLED = Path(__file__).resolve().parents[1] / "bags" / "demo_mixed"


def checked(text):
    """The checked parse alone (what parse_json did on every message before the fast path)."""
    return json.loads(text, parse_constant=_no_constant, parse_float=_finite_float, parse_int=_bounded_int)


def test_bundled_records_parse_as_the_checked_parse_does():
    with AnyReader([BUNDLED], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        texts = [reader.deserialize(raw, c.msgtype).data for c, _, raw in reader.messages()
                 if c.topic in ("/episode/step", "/track/description")]
    assert len(texts) > 3000
    for text in texts:
        got = parse_json(text, "x", 1 << 20)
        assert got == checked(text)
        assert json.dumps(got) == json.dumps(checked(text))  # same types too (1.0 stays a float)


@pytest.mark.parametrize("text, why", [
    ('{"a": 1, "reward_terms": {"speed": 1e400}}', "x: number 1e400 does not fit a float"),  # an unused field
    ('{"a": [1.5, [2.0, -1E+999]]}', "x: number -1E+999 does not fit a float"),
    ('[{"b": {"c": [0.5, {"d": 2e308}]}}]', "x: number 2e308 does not fit a float"),
    ('{"a": -Infinity}', "x: -Infinity is not a JSON number"),
    ('{"a": [NaN]}', "x: NaN is not a JSON number"),
    ('\ufeff{"a": 1}', "x is not JSON: Unexpected UTF-8 BOM"),
    ('{"a": 1,}', "x is not JSON: "),
    ('{"a": [1, {"b": 123456789012345678901234567890}]}', "x: integer 123456789012345678901234567890 has 30 digits"),
    ('{"a": -100000000000000000000}', "x: integer -100000000000000000000 has 21 digits"),
])
def test_a_bad_number_anywhere_is_refused_with_the_checked_message(text, why):
    with pytest.raises(RecordError) as err:
        parse_json(text, "x")
    assert str(err.value).startswith(why)


def test_what_the_checked_parse_accepts_is_accepted_alike():
    for text in ('{"big": 12345678901234567890, "tiny": 1e-400, "neg": -0.0, "low": -99999999999999999999}', "[]", '"s"', "1.5e308",
                 b'{"bytes": 2.5}', '{"nested": ' * 200 + "1" + "}" * 200):
        assert parse_json(text, "x", 1 << 20) == checked(text)


def test_a_step_record_with_an_overflowing_reward_term_is_refused_naming_it():
    good = {"episode": 0, "step": 0, "obs_stamp_ns": 0, "next_obs_stamp_ns": 1, "action": 4, "linear_x": 1.0,
            "angular_z": 0.0, "reward": 0.5}
    text = json.dumps(good | {"reward_terms": {"lane_ratio": 0.25}}).replace("0.25", "1e999")
    with pytest.raises(RecordError, match=r"^episode/step record: number 1e999 does not fit a float$"):
        parse_step_record(text)
    assert parse_step_record(json.dumps(good))["reward"] == 0.5
