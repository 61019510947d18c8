"""The pipeline's output: one :class:`Target` per grasp / plucking target, and the
``harvestd.targets/1`` message of a processed frame (documented in docs/messages.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from drivers.types import RGBDFrame

SCHEMA = "harvestd.targets/1"


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    n = np.linalg.norm(v)
    if not np.isfinite(n) or n == 0:
        raise ValueError("zero or non-finite direction")
    return v / n


def tool_rotation(approach: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """Tool orientation at the action point: tool z along ``approach``, tool x as close
    to the organ ``axis`` as it can be while orthogonal to z (so the gripper's jaws
    close across the organ). Returns a 3x3 rotation whose columns are the tool axes."""
    z = _unit(approach)
    x = np.asarray(axis, dtype=np.float64) - np.dot(axis, z) * z
    if np.linalg.norm(x) < 1e-6:  # axis parallel to approach: any perpendicular will do
        x = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    x = _unit(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def _pose_dict(T: np.ndarray, quaternion_xyzw: np.ndarray | None = None) -> dict:
    """A ``(4, 4)`` rigid pose as the message's ``position`` + ``quaternion_xyzw``
    (``quaternion_xyzw``: its rotation's, when the caller made it already)."""
    T = np.asarray(T, dtype=np.float64)
    if quaternion_xyzw is None:
        from scipy.spatial.transform import Rotation

        quaternion_xyzw = Rotation.from_matrix(T[:3, :3]).as_quat()
    return {"position": [float(v) for v in T[:3, 3]], "quaternion_xyzw": [float(v) for v in quaternion_xyzw]}


@dataclass
class Target:
    """One target, every point and vector in the frame's optical frame (metres).

    ``action_point`` is where the tool acts; ``approach`` the unit direction the tool
    travels as it reaches it; ``axis`` the organ axis through ``axis_point`` (tea: the
    pose line D->C through D); ``tool_rotation`` the suggested 3x3 tool orientation.
    """

    class_name: str
    score: float
    box_xyxy: tuple[float, float, float, float]
    action: str
    action_point: np.ndarray
    approach: np.ndarray
    axis: np.ndarray
    axis_point: np.ndarray
    tool_rotation: np.ndarray
    n_points: int
    n_views: int = 1
    residual_mm: float = 0.0
    #: tea ``harvestd`` only: the stem's length along the shoot, and whether it is long
    #: enough (``min_stem_length_m``) for C to be the stem's foot
    stem_length_mm: float | None = None
    stem_seen: bool | None = None
    #: tea ``harvestd`` only: how far C was continued down the bud's axis past the stem
    #: seen (``bud_stem_m``: a stem seen over less than that is partly hidden); 0: not
    stem_continued_mm: float | None = None
    #: tea ``harvestd`` only: the straight distance from C to the bud's apex B (a short
    #: one is part of ``stem_seen``'s verdict, ``pipeline.min_c_to_b_m``)
    c_to_b_mm: float | None = None
    #: multi-view with the mask vote: the share of the fused points the views' masks
    #: agreed were the shoot's (``pipeline.fuse.mask_vote``); None otherwise
    mask_agreement: float | None = None
    #: multi-view: the median angle (degrees) between the target's axis and each view's
    #: own pose of the shoot (``pipeline.core.view_check``); None with fewer than two
    #: views to pose
    view_spread_deg: float | None = None
    #: tea ``harvestd``: the chance (0-1) that the pose is more than 7.5 deg off, from its
    #: own figures (``pipeline.pose_risk``; a fused target: ``pipeline.pose_risk_fused``);
    #: None with that score null
    pose_risk: float | None = None
    #: tea ``harvestd``: where to look again (``pipeline.plan``), the ``(4, 4)`` pose of a
    #: camera optical frame in this frame, for a target whose stem was continued or is
    #: not trusted; None otherwise
    look_again: np.ndarray | None = None
    #: flower: the flower's diameter ``d`` across its main axis, and how far below its top
    #: centre the plucking point lies (``h``, from ``d`` by its species' line)
    diameter_mm: float | None = None
    pluck_depth_mm: float | None = None
    #: corn: the rolling angle of the leaf's segment this target grasps (degrees, 0-180,
    #: ``arccos(n . [0, 1, 0])`` of its upper face's normal in the robot frame), the spread
    #: of its points' angles, and how many segments its leaf gave (its targets share its box)
    rolling_angle_deg: float | None = None
    rolling_sd_deg: float | None = None
    leaf_segments: int | None = None
    extras: dict = field(default_factory=dict)

    def to_dict(
        self, index: int, quaternion_xyzw: np.ndarray | None = None, look_again_xyzw: np.ndarray | None = None
    ) -> dict:
        """This target as the message's ``targets[index]``; ``quaternion_xyzw``,
        ``look_again_xyzw``: the tool rotation's and the look-again view's quaternions
        when the caller made them already (one scipy call for a whole frame's targets,
        :meth:`FrameResult.to_message`)."""
        if quaternion_xyzw is None:
            from scipy.spatial.transform import Rotation

            quaternion_xyzw = Rotation.from_matrix(self.tool_rotation).as_quat()
        return {
            "id": index,
            "class": self.class_name,
            "score": float(np.clip(self.score, 0.0, 1.0)),
            "box_xyxy": [float(v) for v in self.box_xyxy],
            "action": self.action,
            "action_point": [float(v) for v in self.action_point],
            "approach": [float(v) for v in _unit(self.approach)],
            "axis": [float(v) for v in _unit(self.axis)],
            "axis_point": [float(v) for v in self.axis_point],
            "tool_pose": {
                "position": [float(v) for v in self.action_point],
                "quaternion_xyzw": [float(v) for v in quaternion_xyzw],
            },
            "quality": {
                "n_points": int(self.n_points),
                "n_views": int(self.n_views),
                "residual_mm": float(max(self.residual_mm, 0.0)),
                **({} if self.stem_length_mm is None else {"stem_length_mm": float(self.stem_length_mm)}),
                **({} if self.stem_seen is None else {"stem_seen": bool(self.stem_seen)}),
                **(
                    {}
                    if self.stem_continued_mm is None
                    else {"stem_continued_mm": float(max(self.stem_continued_mm, 0.0))}
                ),
                **({} if self.c_to_b_mm is None else {"c_to_b_mm": float(max(self.c_to_b_mm, 0.0))}),
                **({} if self.mask_agreement is None else {"mask_agreement": float(self.mask_agreement)}),
                **({} if self.view_spread_deg is None else {"view_spread_deg": float(self.view_spread_deg)}),
                **({} if self.pose_risk is None else {"pose_risk": float(np.clip(self.pose_risk, 0.0, 1.0))}),
                **({} if self.diameter_mm is None else {"diameter_mm": float(max(self.diameter_mm, 0.0))}),
                **({} if self.pluck_depth_mm is None else {"pluck_depth_mm": float(self.pluck_depth_mm)}),
                **(
                    {}
                    if self.rolling_angle_deg is None
                    else {"rolling_angle_deg": float(np.clip(self.rolling_angle_deg, 0.0, 180.0))}
                ),
                **(
                    {}
                    if self.rolling_sd_deg is None
                    else {"rolling_sd_deg": float(max(self.rolling_sd_deg, 0.0))}
                ),
                **({} if self.leaf_segments is None else {"leaf_segments": int(self.leaf_segments)}),
            },
            **(
                {}
                if self.look_again is None
                else {"look_again": _pose_dict(self.look_again, look_again_xyzw)}
            ),
        }


@dataclass
class FrameResult:
    """What the pipeline made of one frame: targets and the wall time of each stage."""

    profile: str
    targets: list[Target]
    timings_ms: dict[str, float]
    seq: int
    stamp_ns: int
    host_stamp_ns: int
    frame_id: str
    width: int
    height: int
    T_base_frame: np.ndarray | None = None

    @classmethod
    def empty_for(cls, frame: RGBDFrame, profile: str) -> FrameResult:
        return cls(
            profile,
            [],
            {},
            frame.seq,
            frame.stamp_ns,
            frame.host_stamp_ns,
            frame.frame_id,
            frame.intrinsics.width,
            frame.intrinsics.height,
            frame.T_world_camera,
        )

    def to_message(self, robot: str, camera: str, publish_stamp_ns: int) -> dict:
        """The ``harvestd.targets/1`` message (a plain dict, JSON-ready)."""
        T = None
        if self.T_base_frame is not None:
            T = [float(v) for v in np.asarray(self.T_base_frame).reshape(16)]
        quats: list = []
        looks: list = [None] * len(self.targets)
        if self.targets:  # every rotation's quaternion in one call (scipy's is slow per call)
            from scipy.spatial.transform import Rotation

            again = [i for i, t in enumerate(self.targets) if t.look_again is not None]
            mats = [t.tool_rotation for t in self.targets] + [
                self.targets[i].look_again[:3, :3] for i in again
            ]
            q = Rotation.from_matrix(np.stack(mats)).as_quat()
            quats = list(q[: len(self.targets)])
            for i, qi in zip(again, q[len(self.targets) :], strict=True):
                looks[i] = qi
        return {
            "schema": SCHEMA,
            "robot": robot,
            "camera": camera,
            "profile": self.profile,
            "seq": int(self.seq),
            "stamp_ns": int(self.stamp_ns),
            "host_stamp_ns": int(self.host_stamp_ns),
            "publish_stamp_ns": int(publish_stamp_ns),
            "frame_id": self.frame_id,
            "T_base_frame": T,
            "image": {"width": int(self.width), "height": int(self.height)},
            "targets": [
                t.to_dict(i, q, a) for i, (t, q, a) in enumerate(zip(self.targets, quats, looks, strict=True))
            ],
            "timings_ms": {k: round(float(v), 4) for k, v in self.timings_ms.items()},
        }
