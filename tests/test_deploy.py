"""deploy/ says what the service really accepts: every example config validates, the
deployed default is the embedded one, the Zenoh JSON5 files open as Zenoh configs."""

from pathlib import Path

import pytest
import yaml
import zenoh

from drivers import create
from service import config

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"


def test_deployed_default_is_the_embedded_default():
    assert (DEPLOY / "harvestd.yaml").read_text() == config.default_text()


@pytest.mark.parametrize("path", sorted((DEPLOY / "examples").glob("*.yaml")), ids=lambda p: p.name)
def test_every_example_config_validates(path):
    cfg = config.parse(yaml.safe_load(path.read_text()), str(path))
    assert cfg.robot


def test_the_camera_example_builds_its_camera():
    cfg = config.parse(yaml.safe_load((DEPLOY / "examples" / "camera.yaml").read_text()))
    cam = create("camera", cfg.camera.params(), name=cfg.camera.name)
    assert cam.info()["type"] == "sim"


@pytest.mark.parametrize("path", sorted((DEPLOY / "zenoh").glob("*.json5")), ids=lambda p: p.name)
def test_every_zenoh_file_is_a_zenoh_config(path):
    cfg = zenoh.Config.from_file(str(path))
    assert cfg.get_json("scouting/multicast/enabled") == "false"
