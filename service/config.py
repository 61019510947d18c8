"""The service configuration: one YAML file, validated with pydantic.

Every section has defaults, so an empty file is a valid config (the embedded
default in ``service/defaults/harvestd.yaml`` spells them out; ``deploy/`` holds the
same file and commented examples). A wrong field is reported as one line naming it,
e.g. ``config error: camera.fps: Input should be greater than 0``.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from drivers.errors import ConfigError
from pipeline.config import PipelineConfig

DEFAULT_CONFIG = "harvestd.yaml"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class DeviceSection(BaseModel):
    """A device: ``type`` picks the model, every other key goes to its constructor."""

    model_config = ConfigDict(extra="allow")
    name: str = Field(min_length=1)
    type: str = Field(min_length=1)

    def params(self) -> dict[str, Any]:
        return {"type": self.type, **(self.model_extra or {})}


class LidarSection(DeviceSection):
    """A 2D LiDAR; ``name`` defaults to ``lidar``."""

    name: str = Field("lidar", min_length=1)


class ZenohSection(_Strict):
    """Zenoh session settings; keys set here override those of ``config_file``."""

    mode: Literal["peer", "client", "router"] = "peer"
    listen: list[str] = ["tcp/127.0.0.1:7447"]
    connect: list[str] = []
    multicast: bool = False
    config_file: Path | None = None
    #: reconnect back-off of Zenoh's own transport (its default 1-2-4 s is slow)
    retry_init_ms: int = Field(100, ge=1)
    retry_max_ms: int = Field(500, ge=1)


class BackoffSection(_Strict):
    initial_s: float = Field(0.2, gt=0)
    max_s: float = Field(5.0, gt=0)
    factor: float = Field(2.0, ge=1)


class RecordSection(_Strict):
    """``service.record``: keep the frames the pipeline is given, to replay them later
    (``camera: {type: replay, path: <session folder>}``; drivers/recording.py)."""

    #: the folder under which each start of the service writes one session folder,
    #: ``<YYYYmmdd-HHMMSS>-<camera>``; None: nothing is recorded
    dir: Path | None = None
    #: at most one frame in this many seconds (0: every frame the pipeline is given)
    every_s: float = Field(1.0, ge=0)
    #: a session stops recording at this many frames or megabytes (the service runs on)
    max_frames: int = Field(5000, ge=1)
    max_mb: float = Field(2000.0, gt=0)
    #: ... or when its disk has less than this left (the robot's other files need room)
    min_free_mb: float = Field(1000.0, ge=0)


class ServiceSection(_Strict):
    read_timeout_s: float = Field(1.0, gt=0)
    status_period_s: float = Field(1.0, gt=0)
    #: a frame older than this (host clock) when processing would start is dropped
    max_frame_age_s: float = Field(0.5, gt=0)
    reconnect: BackoffSection = BackoffSection()
    #: where a frame's pose (``T_world_camera``, world = the arm's ``base``) comes from:
    #: ``driver`` as the driver gives it (the simulator: its reported pose; a real
    #: camera: none); ``fixed``: ``arm_client.T_base_camera`` (a fixed mount); ``arm``:
    #: the arm's tool pose at capture (``harvestd/<robot>/arm/state``) times the
    #: hand-eye ``arm_client.T_tool_camera`` (eye-in-hand: what multi-view fusion needs)
    camera_pose: Literal["driver", "fixed", "arm"] = "driver"
    #: ``camera_pose: arm``: a frame waits at most this long for the arm state after
    #: it; with no arm state this close around it, it goes unposed (``frames_unposed``)
    camera_pose_max_gap_s: float = Field(0.3, gt=0)
    #: on the arm client's ``executed`` event (``harvestd/<robot>/arm/events``) the
    #: pipeline's fusion window forgets its views before the next frame: a pick changed
    #: the scene, and views from before it still show the shoot it took (a track that
    #: outlives its shoot is a target where nothing is); counted ``views_forgotten``
    forget_views_on_pick: bool = False
    #: how the capture thread reads the camera: ``continuous`` reads every frame into
    #: the newest-frame mailbox (a real device streams anyway: the freshest frame is
    #: ready when the pipeline is); ``on_demand`` reads one frame each time the
    #: pipeline is ready for one; ``auto`` is ``on_demand`` for a camera that makes its
    #: frames on the host as they are read (the simulator in real time, whose frames
    #: the pipeline would mostly drop after paying for their noise) and ``continuous``
    #: otherwise
    capture: Literal["auto", "continuous", "on_demand"] = "auto"
    record: RecordSection = RecordSection()


def _matrix(v: Any, field: str) -> list[float] | None:
    if v is None:
        return None
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.size != 16 or not np.all(np.isfinite(a)):
        raise ValueError(f"{field} must be 16 finite numbers (row-major 4x4)")
    T = a.reshape(4, 4)
    R = T[:3, :3]
    if not np.allclose(T[3], [0, 0, 0, 1]) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6):
        raise ValueError(f"{field} must be a rigid transform (orthonormal rotation, last row 0 0 0 1)")
    return [float(x) for x in a]


class WorkspaceSection(_Strict):
    """Axis-aligned box in the ``base`` frame, metres; no commanded pose leaves it."""

    min: tuple[float, float, float] = (-0.40, 0.15, -0.10)
    max: tuple[float, float, float] = (0.40, 0.75, 0.45)

    @model_validator(mode="after")
    def _ordered(self) -> WorkspaceSection:
        if not all(a < b for a, b in zip(self.min, self.max, strict=True)):
            raise ValueError(f"min must be below max on every axis, got min={self.min} max={self.max}")
        return self


class ArmClientSection(_Strict):
    #: cameras whose targets are consumed; "*" = every camera of this robot
    cameras: list[str] = ["*"]
    max_age_s: float = Field(0.5, gt=0, description="targets older than this are stale")
    workspace: WorkspaceSection = WorkspaceSection()
    speed_mps: float = Field(0.25, gt=0)
    accel_mps2: float = Field(0.5, gt=0)
    max_speed_mps: float = Field(0.5, gt=0)
    max_accel_mps2: float = Field(1.5, gt=0)
    pre_approach_m: float = Field(0.06, ge=0)
    retreat_m: float = Field(0.08, ge=0)
    #: refuse tea targets marked ``quality.stem_seen: false`` (the stem's foot was hidden,
    #: the cut would land on the bud or leaf): they are picked from a later view instead
    require_stem_seen: bool = True
    #: refuse targets whose ``quality.mask_agreement`` (the share of a fused shoot's
    #: points its views' masks agreed on) is below this: where the views disagree by
    #: more than 5 %, the pose line is wrong half the time (docs/tea-pose.md); 0: off
    min_mask_agreement: float = Field(0.95, ge=0, le=1)
    #: refuse tea targets whose C, and the picking point with it, was continued down the
    #: bud's axis past the stem seen (``quality.stem_continued_mm``) by more than this:
    #: the cut would land on stem no view saw, perhaps behind an old leaf; None: no limit
    #: (targets with under 10 mm of stem seen are refused by ``require_stem_seen``)
    max_stem_continued_mm: float | None = Field(None, ge=0)
    #: refuse targets whose ``quality.view_spread_deg`` (the median angle between the
    #: fused pose and each view's own pose of the shoot; multi-view only) is above this:
    #: a fused pose its views do not support is a gross error (docs/tea-pose.md, "The
    #: views' own poses"); None: off
    max_view_spread_deg: float | None = Field(30.0, ge=0, le=180)
    #: refuse targets whose ``quality.pose_risk`` (a harvestd pose's chance of being more
    #: than 7.5 deg off, from its own figures: ``pipeline.pose_risk`` for one view,
    #: ``pipeline.pose_risk_fused`` for a fused one) is above this: at 0.5, on fresh
    #: simulated scenes with the bundled model, it refuses some 5 % of the trusted one-view
    #: targets and about 2 % of the fused ones the other checks let through, most of the gross
    #: errors among them, and about 1 % of the good ones (docs/tea-pose.md, "What one
    #: view's pose says of itself", "What a fused pose says of itself"); None: off
    max_pose_risk: float | None = Field(0.5, gt=0, le=1)
    #: refuse targets whose detection ``score`` is below this: the segmenter's own
    #: threshold (``pipeline.segmenter.conf``, 0.25) lets through things that are not
    #: shoots; in the simulated eye-in-hand loop two picks 44 and 109 mm from any shoot
    #: were single views scored 0.25-0.26, the picks that hit above 0.78 (README, "The
    #: eye-in-hand loop"); 0: off
    min_score: float = Field(0.0, ge=0, le=1)
    #: refuse a target within 10 mm (``planning.TRIED_RADIUS_M``) of this many picks the
    #: arm has executed: a shoot still there after a pick was missed, and posed again
    #: within 10 mm of that pick it is the same pose, which misses again (in the simulated
    #: default demo one shoot posed 35 mm off was picked three times in 30 s); a shoot the
    #: pick moved further is another place. 1: never twice at one place; None: no limit
    max_tries_per_place: int | None = Field(1, ge=1)
    #: static pose of the camera in base (fixed mount); used when a message has none
    T_base_camera: list[float] | None = None
    #: hand-eye extrinsic (eye-in-hand): camera pose in the tool frame
    T_tool_camera: list[float] | None = None
    #: eye-in-hand (needs ``T_tool_camera``): when every target of a message is refused
    #: because its stem was not seen or was continued too far, move the camera to the
    #: best such target's ``look_again`` pose (pipeline.plan: opposite the views that
    #: saw it, looking at C) and hold it ``look_again_dwell_s``, so that the pipeline's
    #: next frames add that view; once per place (``LOOKED_RADIUS_M`` of its action point)
    look_again: bool = False
    look_again_dwell_s: float = Field(1.0, ge=0, le=30)
    #: where the arm waits for targets, UR ``[x, y, z, rx, ry, rz]`` in base (metres,
    #: rotation vector): when the arm has made no move for ``observe_idle_s`` and is not
    #: there, it goes back (after a pick, or a look that found nothing to pick); for an
    #: eye-in-hand camera, the pose it surveys the plants from. None: it stays where it is
    observe_pose: list[float] | None = None
    observe_idle_s: float = Field(1.5, gt=0, le=600)
    #: with no message on the bus for this long while moving, the arm is stopped
    input_timeout_s: float = Field(2.0, gt=0)
    state_period_s: float = Field(0.1, gt=0)

    _tb = field_validator("T_base_camera")(lambda v: _matrix(v, "T_base_camera"))
    _tt = field_validator("T_tool_camera")(lambda v: _matrix(v, "T_tool_camera"))

    @field_validator("observe_pose")
    @classmethod
    def _ur_pose(cls, v: list[float] | None) -> list[float] | None:
        if v is not None and (len(v) != 6 or not np.all(np.isfinite(v))):
            raise ValueError(
                "observe_pose must be 6 finite numbers: x, y, z (m), rx, ry, rz (rotation vector)"
            )
        return v

    @model_validator(mode="after")
    def _limits(self) -> ArmClientSection:
        if self.speed_mps > self.max_speed_mps:
            raise ValueError(f"speed_mps {self.speed_mps} exceeds max_speed_mps {self.max_speed_mps}")
        if self.accel_mps2 > self.max_accel_mps2:
            raise ValueError(f"accel_mps2 {self.accel_mps2} exceeds max_accel_mps2 {self.max_accel_mps2}")
        if self.observe_pose is not None:
            lo, hi = np.array(self.workspace.min), np.array(self.workspace.max)
            xyz = np.array(self.observe_pose[:3])
            if np.any(xyz < lo) or np.any(xyz > hi):
                raise ValueError(f"observe_pose {self.observe_pose[:3]} is outside the workspace")
        if self.look_again and self.T_tool_camera is None:
            raise ValueError(
                "look_again needs T_tool_camera: the camera it moves is on the arm (eye-in-hand)"
            )
        return self


class Config(_Strict):
    robot: str = Field("robot1", min_length=1, pattern=r"^[A-Za-z0-9_\-]+$")
    camera: DeviceSection = DeviceSection(name="d405", type="sim")
    pipeline: PipelineConfig = PipelineConfig()
    service: ServiceSection = ServiceSection()
    zenoh: ZenohSection = ZenohSection()
    arm: DeviceSection = DeviceSection(name="arm", type="mock")
    arm_client: ArmClientSection = ArmClientSection()
    #: a 2D LiDAR (``type: hokuyo | sim``). No pipeline stage reads it yet: ``harvestd
    #: devices --config`` opens and checks it beside the camera and the arm
    lidar: LidarSection | None = None

    @model_validator(mode="after")
    def _pose_source(self) -> Config:
        need = {"fixed": "T_base_camera", "arm": "T_tool_camera"}.get(self.service.camera_pose)
        if need and getattr(self.arm_client, need) is None:
            raise ValueError(f"service.camera_pose: {self.service.camera_pose} needs arm_client.{need}")
        return self

    @field_validator("camera", "arm", "lidar")
    @classmethod
    def _key_safe(cls, v: DeviceSection | None) -> DeviceSection | None:
        if v is not None and any(c in v.name for c in "/*$?# "):
            raise ValueError(f"name {v.name!r} must not contain '/', '*', '$', '?', '#' or spaces")
        return v


def _one_line(e: ValidationError, prefix: str = "") -> ConfigError:
    err = e.errors()[0]
    loc = ".".join(str(p) for p in err["loc"])
    msg = err["msg"]
    if err["type"] == "extra_forbidden":
        msg = "unknown field (check the spelling; see deploy/ for every field)"
    msg = msg.removeprefix("Value error, ")
    return ConfigError(prefix + loc if loc else prefix.rstrip(".") or "config", msg)


def parse(data: Any, source: str = "config") -> Config:
    """Validate a parsed YAML document; ``ConfigError`` names the first wrong field."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(source, "must be a mapping of sections (robot, camera, pipeline, ...)")
    try:
        return Config.model_validate(data)
    except ValidationError as e:
        raise _one_line(e) from None


class _DuplicateKey(ValueError):
    pass


class _UniqueKeyLoader(yaml.SafeLoader):
    """YAML's safe loader, refusing a key given twice in one mapping. Plain YAML keeps
    the last: a second ``arm_client:`` section pasted below the first would silently
    put the first one's workspace and speeds back to their defaults."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict:
        seen: dict[Any, int] = {}
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            line = key_node.start_mark.line + 1
            try:
                if key in seen:
                    raise _DuplicateKey(
                        f"{key!r} is given twice (lines {seen[key]} and {line}); "
                        "the second would replace the first: merge them"
                    )
                seen[key] = line
            except TypeError:  # an unhashable key: the base class says so
                break
        return super().construct_mapping(node, deep=deep)


def load(path: str | Path | None = None) -> Config:
    """Load ``path``, or the embedded default when None."""
    if path is None:
        text = default_text()
        source = "embedded default"
    else:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(str(p), "no such file")
        text = p.read_text()
        source = str(p)
    try:
        data = yaml.load(text, Loader=_UniqueKeyLoader)
    except _DuplicateKey as e:
        raise ConfigError(source, str(e)) from None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" (line {mark.line + 1})" if mark else ""
        raise ConfigError(source, f"not valid YAML{where}: {getattr(e, 'problem', e)}") from None
    return parse(data, source)


def dump_text(cfg: Config) -> str:
    """``cfg`` as YAML, every field (defaults too): ``load`` of it gives ``cfg`` again."""
    return yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False)


def default_text() -> str:
    """The embedded default config (the same file as ``deploy/harvestd.yaml``)."""
    return resources.files("service").joinpath("defaults", DEFAULT_CONFIG).read_text()
