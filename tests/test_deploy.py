"""deploy/ says what the service really accepts: every example config validates, the
deployed default is the embedded one, the Zenoh JSON5 files open as Zenoh configs, the
systemd units verify."""

from pathlib import Path

import numpy as np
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


CROPS = DEPLOY.parent / "benchmarks" / "crops"


@pytest.mark.parametrize("path", sorted(CROPS.glob("*.yaml")), ids=lambda p: p.name)
def test_every_benchmark_crop_is_a_tea_scene(path):
    from sim_drivers.scene import load_scene_file
    from sim_drivers.tea import TeaSceneParams

    scene = load_scene_file(str(path))
    params = TeaSceneParams.from_dict(scene, str(path))
    assert scene and all(getattr(params, k) != getattr(TeaSceneParams(), k) for k in scene)


def test_the_crop_example_simulates_the_long_stemmed_crop_and_builds_its_camera():
    from sim_drivers.scene import load_scene_file

    example = DEPLOY / "examples" / "tea-crop.yaml"
    assert load_scene_file(str(example)) == load_scene_file(str(CROPS / "long-stems.yaml"))
    cfg = config.parse(yaml.safe_load(example.read_text()), str(example))
    assert cfg.pipeline.harvestd.bud_stem_m == 0.033 and cfg.pipeline.min_c_to_b_m == 0.027
    cam = create("camera", cfg.camera.params(), name=cfg.camera.name)
    assert cam.scene_params.stem_length_mm == (30.0, 60.0)


def test_the_eye_in_hand_example_starts_with_the_default_view_and_a_true_calibration():
    from sim_drivers.mock_arm import MockArm

    cfg = config.parse(yaml.safe_load((DEPLOY / "examples" / "sim-eye-in-hand.yaml").read_text()))
    true_mount = np.reshape(cfg.camera.params()["path"]["T_tool_camera"], (4, 4))
    np.testing.assert_array_equal(true_mount, np.reshape(cfg.arm_client.T_tool_camera, (4, 4)))
    arm = create("arm", cfg.arm.params(), name=cfg.arm.name)
    assert isinstance(arm, MockArm) and cfg.service.camera_pose == "arm" and cfg.arm_client.look_again
    np.testing.assert_allclose(cfg.arm_client.observe_pose, arm.home.to_ur(), atol=1e-8)
    cam = create("camera", cfg.camera.params(), name=cfg.camera.name)
    cam.mount(lambda: arm.pose_now().matrix)
    default = config.load(None)
    static = create("camera", default.camera.params(), name=default.camera.name)
    np.testing.assert_allclose(cam.path(0), static.path(0), atol=1e-6)  # 7-digit sines in the file
    assert cfg.pipeline.fuse.views == 3 and cfg.pipeline.fuse.same_view_m == 0.01


@pytest.mark.parametrize("unit", ["harvestd.service", "harvestd-arm.service"])
def test_the_systemd_units_verify_without_a_warning(unit, tmp_path):
    import shutil
    import subprocess
    import sys

    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip("systemd-analyze is not installed here")
    text = (DEPLOY / "systemd" / unit).read_text()
    assert "/opt/harvestd/.venv/bin/harvestd" in text
    # the installed path does not exist here: point it at this environment's console script
    exe = Path(sys.executable).parent / "harvestd"
    (tmp_path / unit).write_text(text.replace("/opt/harvestd/.venv/bin/harvestd", str(exe)))
    cmd = [analyze, "verify", "--man=no", str(tmp_path / unit)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and proc.stdout + proc.stderr == "", proc.stdout + proc.stderr
