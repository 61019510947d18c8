"""The bus messages' validation: the schemas' compiled check takes exactly what
jsonschema takes (on named mutations and on thousands of random ones of every
schema), and the errors are still jsonschema's, naming the field."""

from __future__ import annotations

import copy
import json

import jsonschema
import pytest
from helpers_messages import arm_event_message, look_down, target, targets_message

from service.messages import SCHEMAS, MessageError, _fast_check, decode, encode, schema, validate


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


def _bases() -> list[dict]:
    """A valid message of every schema, as harvestd's nodes publish them."""
    import time

    import drivers
    from service.config import parse
    from service.runner import PerceptionService

    cfg = parse({"camera": {"name": "cam0", "type": "sim"}})
    camera = drivers.create("camera", cfg.camera.params(), name="cam0")
    status = PerceptionService(cfg, None, camera, None).status_message()
    status["error"] = "camera cam0: a problem"
    now = time.time_ns()
    state = {
        "schema": "harvestd.arm_state/1",
        "robot": "robot1",
        "stamp_ns": now,
        "host_stamp_ns": now,
        "tcp_pose": {"position": [0.1, 0.4, 0.3], "quaternion_xyzw": [0.0, 0.0, 0.0, 1.0]},
        "joints_rad": [0.0, -1.2, 1.5, 0.1, 0.2, 0.3],
        "moving": True,
    }
    event = {**arm_event_message("rejected", camera="cam0", seq=4), "reason": "stale"}
    event["counters"] = {"received": 3, "stale": 1}
    msgs = [targets_message(targets=[target(0), target(1)], T_base_frame=look_down()), status, state, event]
    assert {m["schema"] for m in msgs} == set(SCHEMAS)
    return [validate(m) for m in msgs]


#: what a mutation puts in a message's place
_VALUES = [
    None,
    True,
    False,
    0,
    -1,
    1,
    2.5,
    -0.5,
    500.0,
    2**70,
    float("nan"),
    "",
    "x",
    "tea",
    [],
    [1.0, 2.0, 3.0],
    {},
    {"a": 1},
]


def _paths(node, path=()):
    yield path
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _paths(v, (*path, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _paths(v, (*path, i))


def _mutated(base: dict, rng) -> dict:
    msg = copy.deepcopy(base)
    for _ in range(rng.integers(1, 3)):
        paths = [p for p in _paths(msg) if p]
        path = paths[rng.integers(len(paths))]
        parent = msg
        for key in path[:-1]:
            parent = parent[key]
        how = rng.integers(4)
        if how == 0 and isinstance(parent, dict):
            del parent[path[-1]]  # a field missing
        elif how == 1 and isinstance(parent, dict):
            parent["unknown_field"] = 1.0  # one too many
        elif how == 2 and isinstance(parent, list):
            parent.append(copy.deepcopy(parent[-1]))  # an array one longer
        else:
            parent[path[-1]] = copy.deepcopy(_VALUES[rng.integers(len(_VALUES))])
    return msg


def test_the_compiled_check_agrees_with_jsonschema_on_thousands_of_messages():
    import numpy as np

    rng = np.random.default_rng(7)
    counts = {name: [0, 0] for name in SCHEMAS}  # valid, invalid
    for base in _bases():
        name = base["schema"]
        fast = _fast_check(name)
        assert fast is not None, f"{name}: the schema has a keyword the check does not compile"
        plain = jsonschema.validators.validator_for(schema(name))(schema(name))
        assert fast(base) and plain.is_valid(base)
        for _ in range(1500):
            msg = _mutated(base, rng)
            ok = plain.is_valid(msg)
            assert fast(msg) == ok, (name, msg)
            counts[name][not ok] += 1
            if not ok:  # refused the long way round, with jsonschema's own message
                with pytest.raises(MessageError):
                    validate(msg)
    for name, (valid, invalid) in counts.items():
        assert valid >= 50 and invalid >= 500, (name, valid, invalid)  # both sides were tried


@pytest.mark.parametrize("value", [[1], {"a": 1}, None, 3])
def test_a_schema_field_that_is_no_name_is_a_message_error(value):
    # a list or a dict there once raised TypeError (unhashable) out of decode, past the
    # bus's MessageError handler, so the message went uncounted
    with pytest.raises(MessageError, match="^schema: unknown message schema"):
        decode(json.dumps({"schema": value}).encode())


def test_a_payload_nested_thousands_deep_is_a_message_error():
    # json.loads raises RecursionError there, which would escape the bus's handler
    with pytest.raises(MessageError, match="nested too deeply"):
        decode(b"[" * 100_000 + b"]" * 100_000)
