"""The bus messages' validation: the shortcuts for arrays of numbers and for plain
fields take nothing that jsonschema itself would refuse, and the errors still name
the field."""

from __future__ import annotations

import copy

import jsonschema
import pytest
from helpers_messages import look_down, target, targets_message

from service.messages import MessageError, decode, encode, schema, validate


def _plain_errors(msg: dict) -> list[str]:
    """What jsonschema's own validator of the schema says, without our shortcut."""
    s = schema(msg["schema"])
    cls = jsonschema.validators.validator_for(s)
    return sorted(e.message for e in cls(s).iter_errors(msg))


def _mutations():
    base = targets_message(targets=[target(0), target(1)], T_base_frame=look_down())
    yield "valid", base, None
    for name, path, value in [
        ("a bool in a point", ("targets", 1, "action_point", 2), True),
        ("a string in a direction", ("targets", 0, "approach", 0), "0.0"),
        ("a None in the box", ("targets", 0, "box_xyxy", 3), None),
        ("a nested list in a quaternion", ("targets", 1, "tool_pose", "quaternion_xyzw", 0), [0.0]),
        ("a point of two numbers", ("targets", 0, "axis_point"), [0.0, 0.1]),
        ("a point of four numbers", ("targets", 0, "action_point"), [0.0, 0.1, 0.2, 0.3]),
        ("a transform with a bool", ("T_base_frame", 5), False),
        ("a point that is a dict", ("targets", 0, "axis"), {"x": 1.0}),
        ("a score above 1", ("targets", 1, "score"), 1.5),
        ("a negative id", ("targets", 0, "id"), -1),
        ("an empty class", ("targets", 0, "class"), ""),
        ("an unknown action", ("targets", 1, "action"), "cut"),
        ("a bool for a count", ("targets", 0, "quality", "n_points"), True),
        ("a fraction for a count", ("targets", 0, "quality", "n_views"), 1.5),
        ("a string for a flag", ("targets", 1, "quality", "stem_seen"), "yes"),
        ("an agreement above 1", ("targets", 1, "quality", "mask_agreement"), 1.2),
        ("a negative residual", ("targets", 0, "quality", "residual_mm"), -0.1),
        ("an image 0 wide", ("image", "width"), 0),
        ("an empty frame id", ("frame_id",), ""),
        ("an unknown profile", ("profile",), "wheat"),
        ("a negative timing", ("timings_ms", "segment"), -1.0),
        ("a string for a sequence number", ("seq",), "3"),
    ]:
        msg = copy.deepcopy(base)
        node = msg
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value
        yield name, msg, "/".join(str(p) for p in path[: 3 if path[0] == "targets" else 1])


@pytest.mark.parametrize("name,msg,where", list(_mutations()), ids=[m[0] for m in _mutations()])
def test_fields_are_checked_as_jsonschema_checks_them(name, msg, where):
    plain = _plain_errors(msg)
    if where is None:
        assert plain == []
        assert validate(msg) is msg
        return
    assert plain, f"{name}: the mutation must be invalid for jsonschema itself"
    with pytest.raises(MessageError) as e:
        validate(msg)
    assert str(e.value).startswith(where), (name, str(e.value))


def test_what_jsonschema_takes_passes_the_long_way_round_too():
    msg = targets_message(targets=[target(0)])
    msg["targets"][0]["action_point"] = [0, 1, 0.25]  # JSON has one number type
    msg["targets"][0]["score"] = 1  # an integer is a number
    msg["targets"][0]["quality"]["n_points"] = 500.0  # draft 2020-12: 500.0 is an integer
    msg["targets"][0]["quality"]["stem_seen"] = False
    assert _plain_errors(msg) == []
    assert validate(msg) is msg


def test_a_nan_is_refused_on_the_way_out_naming_where_it_is():
    msg = targets_message(targets=[target(0), target(1)])
    msg["targets"][1]["approach"][2] = float("nan")
    with pytest.raises(MessageError, match="^targets/1/approach/2: not a number JSON can carry"):
        encode(msg)
    msg["targets"][1]["approach"][2] = 1.0
    msg["timings_ms"]["total"] = float("inf")
    with pytest.raises(MessageError, match="^timings_ms/total: "):
        encode(msg)
    msg["timings_ms"]["total"] = 3.0
    assert decode(encode(msg), "harvestd.targets/1") == msg
