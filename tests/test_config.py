"""The service config and the command-line Zenoh options applied on top of it.

A config error is one line naming the field; the Zenoh options override the config's
``zenoh`` section (``--zenoh-config`` replaces it); nodes beside the perception service
connect to its endpoints instead of fighting over them.
"""

from __future__ import annotations

import json

import pytest

from drivers.errors import ConfigError
from service.bus import zenoh_config
from service.cli import apply_zenoh_options, connecting_side
from service.config import ZenohSection, load, parse


def test_the_embedded_default_is_a_valid_config_with_a_sim_camera_and_multicast_off():
    cfg = load(None)
    assert cfg.camera.type == "sim" and cfg.arm.type == "mock"
    assert cfg.zenoh.multicast is False
    assert cfg.zenoh.listen == ["tcp/127.0.0.1:7447"]


def test_an_empty_file_is_the_defaults(tmp_path):
    p = tmp_path / "empty.yaml"
    p.write_text("")
    assert load(p) == parse({})


@pytest.mark.parametrize(
    ("doc", "field", "problem"),
    [
        ({"service": {"read_timout_s": 1.0}}, "service.read_timout_s", "unknown field"),
        ({"service": {"read_timeout_s": -1}}, "service.read_timeout_s", "greater than 0"),
        ({"robot": "has space"}, "robot", "pattern"),
        ({"camera": {"name": "a/b", "type": "sim"}}, "camera", "must not contain"),
        ({"zenoh": {"mode": "router2"}}, "zenoh.mode", "'peer'"),
    ],
)
def test_a_wrong_field_is_one_line_naming_it(doc, field, problem):
    with pytest.raises(ConfigError) as e:
        parse(doc)
    assert e.value.field == field
    assert problem in e.value.problem
    assert "\n" not in str(e.value)


def test_a_missing_file_and_bad_yaml_name_the_file(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        load(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("service:\n  read_timeout_s: [1,\n")
    with pytest.raises(ConfigError) as e:
        load(bad)
    assert e.value.field == str(bad) and "not valid YAML" in e.value.problem


def test_a_section_or_key_given_twice_is_refused_not_silently_replaced(tmp_path):
    # a calibration snippet pasted below the config's own arm_client would otherwise
    # put the first section's workspace and speeds back to their defaults
    twice = tmp_path / "twice.yaml"
    twice.write_text(
        "arm_client:\n  speed_mps: 0.1\n  workspace: {min: [-0.2, 0.3, 0.05], max: [0.2, 0.6, 0.3]}\n"
        "camera: {type: sim}\n"
        "arm_client:\n  T_tool_camera: [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]\n"
    )
    with pytest.raises(ConfigError, match=r"'arm_client' is given twice \(lines 1 and 5\)"):
        load(twice)
    inner = tmp_path / "inner.yaml"
    inner.write_text("camera: {type: sim, seed: 1, seed: 2}\n")
    with pytest.raises(ConfigError, match="'seed' is given twice"):
        load(inner)


def endpoints(section: ZenohSection) -> tuple[object, object, object, object]:
    z = zenoh_config(section)
    return (
        json.loads(z.get_json("mode")),
        json.loads(z.get_json("listen/endpoints")),
        json.loads(z.get_json("connect/endpoints")),
        json.loads(z.get_json("scouting/multicast/enabled")),
    )


def test_command_line_endpoints_and_mode_override_the_section_and_keep_the_rest():
    section = load(None).zenoh
    out = apply_zenoh_options(
        section, connect=["tcp/127.0.0.1:9001", "tcp/127.0.0.1:9002"], listen=["tcp/127.0.0.1:9003"]
    )
    assert endpoints(out) == (
        "peer",
        ["tcp/127.0.0.1:9003"],
        ["tcp/127.0.0.1:9001", "tcp/127.0.0.1:9002"],
        False,
    )
    assert apply_zenoh_options(section, mode="client").mode == "client"
    assert apply_zenoh_options(section) == section  # nothing given, nothing changed


def test_zenoh_config_file_replaces_the_section_and_endpoint_options_still_override(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text(
        '// a Zenoh file\n{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:9100"] },\n'
        "  scouting: { multicast: { enabled: false } } }\n"
    )
    section = load(None).zenoh  # listens on 7447: must not leak over the file
    out = apply_zenoh_options(section, zenoh_config=str(f))
    mode, listen, connect, multicast = endpoints(out)
    assert listen == ["tcp/127.0.0.1:9100"] and multicast is False
    out = apply_zenoh_options(section, zenoh_config=str(f), connect=["tcp/127.0.0.1:9200"])
    assert endpoints(out)[1:3] == (["tcp/127.0.0.1:9100"], ["tcp/127.0.0.1:9200"])


def test_a_bad_zenoh_option_is_a_config_error_naming_it(tmp_path):
    with pytest.raises(ConfigError) as e:
        zenoh_config(apply_zenoh_options(load(None).zenoh, listen=["notanendpoint"]))
    assert e.value.field == "zenoh.listen" and "notanendpoint" in e.value.problem
    assert ".rs:" not in e.value.problem  # Zenoh's source locations are noise to a user
    with pytest.raises(ConfigError) as e:
        zenoh_config(apply_zenoh_options(load(None).zenoh, zenoh_config=str(tmp_path / "none.json5")))
    assert e.value.field == "zenoh.config_file"
    broken = tmp_path / "broken.json5"
    broken.write_text("{ mode: ")
    with pytest.raises(ConfigError) as e:
        zenoh_config(apply_zenoh_options(load(None).zenoh, zenoh_config=str(broken)))
    assert e.value.field == "zenoh.config_file" and str(broken) in e.value.problem


def test_a_client_node_connects_to_the_services_endpoint_instead_of_listening_on_it():
    section = load(None).zenoh
    side = connecting_side(section)
    assert side.listen == [] and side.connect == ["tcp/127.0.0.1:7447"]
    assert side.multicast is False
    assert endpoints(side)[1:3] == ([], ["tcp/127.0.0.1:7447"])
    # A section that says where to connect is used as written.
    routed = ZenohSection(mode="client", connect=["tcp/192.0.2.1:7447"], listen=[])
    assert connecting_side(routed) == routed
    # And the command line still has the last word.
    out = apply_zenoh_options(side, listen=["tcp/127.0.0.1:9300"])
    assert out.listen == ["tcp/127.0.0.1:9300"] and out.connect == ["tcp/127.0.0.1:7447"]
