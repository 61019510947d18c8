"""Specification of service.arm_client.ArmClient, end to end on real Zenoh sessions.

Each test runs the client on its own Zenoh peer (127.0.0.1, a free port, multicast
off) with a MockArm, and a second, separate Zenoh session that plays the perception
node: it publishes hand-made ``harvestd.targets/1`` messages and listens to the arm's
events and state. What is checked is behaviour (which poses the arm was commanded,
which events and counters came out), never how fast.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
from helpers_messages import look_down, target, targets_message

from drivers.errors import DriverError
from drivers.types import Pose
from service.arm_client import MESSAGE_OUTCOMES, ArmClient
from service.bus import Bus, arm_events_key, arm_state_key, targets_key
from service.config import Config, ZenohSection, parse
from service.messages import validate
from service.planning import Box
from sim_drivers.mock_arm import MockArm

CAMERA = "d405"
# Camera 40 cm above the plants looking down; a target 25 cm in front of it sits at
# z = 0.15 in base, so the plan is pre-approach z 0.21, approach 0.15, retreat 0.23.
T_CAM = look_down((0.0, 0.45, 0.40))
EXPECTED = {"pre_approach": [0.0, 0.45, 0.21], "approach": [0.0, 0.45, 0.15], "retreat": [0.0, 0.45, 0.23]}


def wait_until(pred: Callable[[], Any], timeout_s: float = 5.0) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(0.01)
    return pred()


class Rig:
    """The arm client with a MockArm on one Zenoh peer, and a perception stand-in on
    another."""

    def __init__(
        self,
        robot: str,
        zenoh_pair: tuple[ZenohSection, ZenohSection],
        arm_client: dict[str, Any],
        arm: dict[str, Any],
    ) -> None:
        listener, connector = zenoh_pair
        self.robot = robot
        self.cfg: Config = parse(
            {"robot": robot, "zenoh": listener.model_dump(mode="json"), "arm_client": arm_client}
        )
        self.arm = MockArm(**arm)
        self.client_bus = Bus(self.cfg.zenoh, robot, "arm-client")
        self.client = ArmClient(self.cfg, self.client_bus, self.arm)
        self.peer = Bus(connector, robot, "perception")
        self.events: list[dict[str, Any]] = []
        self.states: list[dict[str, Any]] = []
        self._lock = threading.Lock()
        self._pubs: dict[str, Any] = {}

    def __enter__(self) -> Rig:
        self.client_bus.open()
        self.client.start()
        self.peer.open()
        # Events first: once a state arrives, the earlier declaration has reached the
        # client's session too (puts before that would be lost).
        self.peer.subscribe(arm_events_key(self.robot), self._keep(self.events))
        self.peer.subscribe(arm_state_key(self.robot), self._keep(self.states))
        assert wait_until(lambda: self.states), "no arm state from the client"
        return self

    def __exit__(self, *exc: object) -> None:
        self.client.stop()
        self.peer.close()
        self.client_bus.close()

    def _keep(self, into: list[dict[str, Any]]) -> Callable[..., None]:
        def cb(msg: dict[str, Any], _sample: Any) -> None:
            with self._lock:
                into.append(msg)

        return cb

    def publisher(self, camera: str = CAMERA, wait: bool = True):
        if camera not in self._pubs:
            pub = self.peer.publisher(targets_key(self.robot, camera))
            assert not wait or pub.wait_matched(5.0), "the client never subscribed"
            self._pubs[camera] = pub
        return self._pubs[camera]

    def send(self, camera: str = CAMERA, wait: bool = True, idle: bool = True, **kw: Any) -> dict[str, Any]:
        """Publish a targets message; with ``idle`` (the default) once the client has
        finished what it was executing (:meth:`wait_idle`), so that a test's next
        message is not dropped as ``busy`` for landing a moment after the last event."""
        if idle:
            self.wait_idle()
        kw.setdefault("T_base_frame", T_CAM)
        msg = targets_message(robot=self.robot, camera=camera, **kw)
        self.publisher(camera, wait).put(msg)
        return msg

    def wait_idle(self) -> None:
        """Until the client has finished the message it was executing: its last event
        goes out a moment before it is ready for the next one, and a message that lands
        in between is dropped as ``busy`` (by design: perception sends a newer one)."""
        assert wait_until(lambda: self.client.summary()["state"] != "executing"), self.client.summary()

    def send_raw(self, payload: bytes, camera: str = CAMERA) -> None:
        self.publisher(camera)  # waits until the client's subscriber is known
        self.peer.session.put(targets_key(self.robot, camera), payload)

    def events_of(self, event: str, reason: str | None = None) -> list[dict[str, Any]]:
        with self._lock:
            return [
                e for e in self.events if e["event"] == event and (reason is None or e["reason"] == reason)
            ]

    def movels(self) -> list[Any]:
        return [c for c in self.arm.commands if c.kind == "movel"]


@pytest.fixture
def rig(request, zenoh_pair) -> Iterator[Callable[..., Rig]]:
    """Factory: ``rig(arm_client_section, **mock_arm_kwargs)``, started; one per test."""
    made: list[Rig] = []

    def make(arm_client: dict[str, Any] | None = None, **arm: Any) -> Rig:
        assert not made, "one rig per test (it owns the test's Zenoh port)"
        arm.setdefault("time_scale", 0.02)
        robot = request.node.name[:40].replace("[", "_").replace("]", "")
        made.append(Rig(robot, zenoh_pair, arm_client or {}, arm))
        return made[0].__enter__()

    yield make
    for r in made:
        r.__exit__(None, None, None)


def assert_every_message_counted(counters: dict[str, int]) -> None:
    assert counters["received"] == sum(counters[k] for k in MESSAGE_OUTCOMES), counters


# -- the happy path --------------------------------------------------------------------


def test_a_valid_target_is_executed_pre_approach_approach_retreat_inside_the_workspace(rig):
    r = rig()
    r.send(seq=7)
    assert wait_until(lambda: r.events_of("executed")), r.events

    box = Box(np.array(r.cfg.arm_client.workspace.min), np.array(r.cfg.arm_client.workspace.max))
    moves = r.movels()
    assert [c.outcome for c in moves] == ["reached"] * 3
    for cmd, name in zip(moves, EXPECTED, strict=True):
        np.testing.assert_allclose(cmd.pose.position, EXPECTED[name], atol=1e-9)
        np.testing.assert_allclose(cmd.pose.rotation[:, 2], [0.0, 0.0, -1.0], atol=1e-9)  # tool down
        assert box.contains(cmd.pose.position)
        assert (cmd.speed_mps, cmd.accel_mps2) == (r.cfg.arm_client.speed_mps, r.cfg.arm_client.accel_mps2)

    (accepted,) = r.events_of("accepted")
    assert accepted["target"]["camera"] == CAMERA and accepted["target"]["seq"] == 7
    assert accepted["target"]["frame_source"] == "message"
    assert [p["name"] for p in accepted["poses"]] == list(EXPECTED)
    for p in accepted["poses"]:
        np.testing.assert_allclose(p["position"], EXPECTED[p["name"]], atol=1e-9)
    for e in r.events:
        validate(e, "harvestd.arm_event/1")
    c = r.client.counters
    assert (c["accepted"], c["executed"], c["moves"], c["aborted"]) == (1, 1, 3, 0)
    assert_every_message_counted(c)


def test_the_best_feasible_target_is_chosen(rig):
    r = rig()
    r.send(
        targets=[
            target(id=0, action_point=(0.0, 0.0, 0.25), score=0.5),
            target(id=1, action_point=(0.1, 0.0, 0.25), score=0.8),
            target(id=2, action_point=(0.0, 0.0, 1.50), score=0.99),  # 1.1 m below base z
        ]
    )
    assert wait_until(lambda: r.events_of("executed"))
    (accepted,) = r.events_of("accepted")
    assert accepted["target"]["id"] == 1
    np.testing.assert_allclose(r.movels()[1].pose.position, [0.1, 0.45, 0.15], atol=1e-9)


def _unseen(t: dict) -> dict:
    t["quality"].update(stem_length_mm=3.0, stem_seen=False)
    return t


def test_a_tea_target_whose_stem_was_not_seen_is_refused_unless_configured(rig):
    r = rig()
    # the best score has no stem: the other one is taken
    seen = target(id=1, action_point=(0.1, 0.0, 0.25), score=0.5)
    r.send(targets=[_unseen(target(id=0, score=0.99)), seen])
    assert wait_until(lambda: r.events_of("executed"))
    (accepted,) = r.events_of("accepted")
    assert accepted["target"]["id"] == 1
    # only unseen stems: rejected with that reason, no motion
    moves = len(r.arm.commands)
    r.send(seq=1, targets=[_unseen(target(id=0)), _unseen(target(id=1, action_point=(0.1, 0.0, 0.25)))])
    assert wait_until(lambda: r.events_of("rejected", "stem_unseen")), r.events
    (rejected,) = r.events_of("rejected", "stem_unseen")
    assert rejected["target"]["refused"] == {"0": "stem_unseen", "1": "stem_unseen"}
    assert len(r.arm.commands) == moves and r.client.counters["stem_unseen"] == 1
    assert_every_message_counted(r.client.counters)


def test_require_stem_seen_off_takes_the_unseen_stem(rig):
    r = rig({"require_stem_seen": False})
    r.send(targets=[_unseen(target(id=0))])
    assert wait_until(lambda: r.events_of("executed")), r.events
    assert r.client.counters["stem_unseen"] == 0


def _continued(t: dict, mm: float) -> dict:
    t["quality"].update(stem_length_mm=18.0 - mm, stem_seen=True, stem_continued_mm=mm)
    return t


def _refused_beside_a_good_one(r, bad: dict, good: dict, reason: str) -> None:
    """``bad`` (the better score) beside ``good``: ``good`` is taken; ``bad`` alone: the
    message is rejected with ``reason``, no motion."""
    r.send(targets=[bad, good])
    assert wait_until(lambda: r.events_of("executed"))
    (accepted,) = r.events_of("accepted")
    assert accepted["target"]["id"] == good["id"]
    moves = len(r.arm.commands)
    r.send(seq=1, targets=[bad])
    assert wait_until(lambda: r.events_of("rejected", reason)), r.events
    (rejected,) = r.events_of("rejected", reason)
    assert rejected["target"]["refused"] == {str(bad["id"]): reason}
    assert len(r.arm.commands) == moves and r.client.counters[reason] == 1
    assert_every_message_counted(r.client.counters)


def test_a_place_picked_after_a_frame_was_taken_is_not_picked_from_that_frame(rig):
    # max_tries_per_place off: a second try at one place is what the end of this test
    # shows (with the default it is refused: the test after the next)
    r = rig({"max_age_s": 5.0, "max_tries_per_place": None})
    before = time.time_ns()  # a frame taken now, before the pick below
    r.send(seq=1)
    assert wait_until(lambda: r.events_of("executed"))
    moves = len(r.movels())
    # the same shoot, 4 mm off, in a frame from before the pick: it may be gone
    old = r.send(seq=2, host_stamp_ns=before, targets=[target(id=0, action_point=(0.004, 0.0, 0.25))])
    assert wait_until(lambda: r.events_of("rejected", "just_picked")), r.events
    (rejected,) = r.events_of("rejected", "just_picked")
    assert rejected["target"] == {"camera": CAMERA, "seq": 2, "refused": {"0": "just_picked"}}
    assert len(r.movels()) == moves
    assert old["host_stamp_ns"] < r.events_of("executed")[0]["stamp_ns"]  # the frame predates the pick
    # beside it, in that old frame, another shoot is picked
    other = target(id=1, action_point=(0.1, 0.0, 0.25), score=0.5)
    r.send(seq=3, host_stamp_ns=before, targets=[target(id=0), other])
    assert wait_until(lambda: len(r.events_of("executed")) == 2), r.events
    assert r.events_of("accepted")[-1]["target"]["id"] == 1
    # a frame taken after the pick that still shows the shoot: the pick failed, go again
    r.send(seq=4)
    assert wait_until(lambda: len(r.events_of("executed")) == 3), r.events
    assert r.client.counters["just_picked"] == 1
    assert_every_message_counted(r.client.counters)


@pytest.mark.parametrize("tries", [1, 2, None])
def test_a_place_picked_max_tries_per_place_times_is_not_picked_again(rig, tries):
    # fresh frames that still show the shoot after each pick: it was missed, and the same
    # view poses it the same way again; a neighbour 20 mm off is another place
    r = rig({"max_tries_per_place": tries})
    limit = 3 if tries is None else tries  # None: no limit (three picks shown)
    for seq in range(limit):
        r.send(seq=seq, targets=[target(id=0, action_point=(0.003 * seq, 0.0, 0.25))])
        assert wait_until(lambda n=seq + 1: len(r.events_of("executed")) == n), r.events
    moves = len(r.movels())
    r.send(seq=limit, targets=[target(id=0, action_point=(0.004, 0.0, 0.25))])
    if tries is None:
        assert wait_until(lambda: len(r.events_of("executed")) == limit + 1), r.events
        assert r.client.counters["tried_here"] == 0
        return
    assert wait_until(lambda: r.events_of("rejected", "tried_here")), r.events
    (rejected,) = r.events_of("rejected", "tried_here")
    assert rejected["target"]["refused"] == {"0": "tried_here"}
    assert len(r.movels()) == moves
    neighbour = target(id=1, action_point=(0.020, 0.0, 0.25), score=0.5)
    r.send(seq=limit + 1, targets=[target(id=0), neighbour])
    assert wait_until(lambda: len(r.events_of("executed")) == limit + 1), r.events
    assert r.events_of("accepted")[-1]["target"]["id"] == 1
    assert r.client.counters["tried_here"] == 1
    assert_every_message_counted(r.client.counters)


def test_max_tries_per_place_is_one_by_default_and_checked():
    from service.config import ArmClientSection

    assert ArmClientSection().max_tries_per_place == 1
    with pytest.raises(ValueError):
        ArmClientSection(max_tries_per_place=0)


def test_a_target_scored_below_min_score_is_refused_and_off_by_default(rig):
    r = rig({"min_score": 0.5})
    faint = target(id=0, score=0.26)
    sure = target(id=1, action_point=(0.1, 0.0, 0.25), score=0.5)  # at the limit: taken
    _refused_beside_a_good_one(r, faint, sure, "low_score")
    assert parse({}).arm_client.min_score == 0.0


def test_a_target_continued_past_its_stem_further_than_allowed_is_refused(rig):
    r = rig({"max_stem_continued_mm": 3.0})
    far = _continued(target(id=0, score=0.99), 6.0)
    near = _continued(target(id=1, action_point=(0.1, 0.0, 0.25), score=0.5), 2.0)
    _refused_beside_a_good_one(r, far, near, "stem_continued")


def test_no_limit_on_the_continued_stem_by_default(rig):
    r = rig()
    r.send(targets=[_continued(target(id=0), 8.0)])
    assert wait_until(lambda: r.events_of("executed")), r.events


def _doubtful(t: dict, agreement: float = 0.9) -> dict:
    t["quality"]["mask_agreement"] = agreement
    return t


def test_a_target_whose_views_disagreed_on_its_mask_is_refused_unless_configured(rig):
    r = rig()
    doubtful = _doubtful(target(id=0, score=0.99))
    agreed = target(id=1, action_point=(0.1, 0.0, 0.25), score=0.5)
    agreed["quality"]["mask_agreement"] = 0.99
    _refused_beside_a_good_one(r, doubtful, agreed, "masks_disagree")


def test_min_mask_agreement_zero_takes_the_doubtful_target(rig):
    r = rig({"min_mask_agreement": 0.0})
    r.send(targets=[_doubtful(target(id=0))])
    assert wait_until(lambda: r.events_of("executed")), r.events


@dataclass(frozen=True)
class PoseLimit:
    """One of the arm client's limits on a pose's own doubt: the quality figure, what
    comes with it, the limit's config key, a value over the default limit and one under
    it, a limit other than the default, and the refusal's reason."""

    key: str
    extra: dict
    limit: str
    over: float
    under: float
    other_limit: float
    reason: str

    def on(self, t: dict, value: float) -> dict:
        t["quality"].update(self.extra, **{self.key: value})
        return t


POSE_LIMITS = [
    # the fused pose against the views' own poses (max_view_spread_deg 30 by default)
    PoseLimit("view_spread_deg", {"n_views": 3}, "max_view_spread_deg", 40.0, 3.0, 25.0, "views_disagree"),
    # a one-view pose's own figures (max_pose_risk 0.5 by default)
    PoseLimit("pose_risk", {"n_views": 1}, "max_pose_risk", 0.8, 0.1, 0.3, "pose_risk"),
    # a fused pose's own figures: the same limit (views that share a wrong mask agree)
    PoseLimit(
        "pose_risk", {"n_views": 3, "view_spread_deg": 2.0}, "max_pose_risk", 0.8, 0.1, 0.3, "pose_risk"
    ),
]


def _limit_id(c: PoseLimit) -> str:
    return f"{c.key}-{c.extra['n_views']}v"


@pytest.mark.parametrize("case", POSE_LIMITS, ids=_limit_id)
def test_a_target_over_a_pose_limit_is_refused_beside_one_under_it(rig, case):
    r = rig()
    doubted = case.on(target(id=0, score=0.99), case.over)
    trusted = case.on(target(id=1, action_point=(0.1, 0.0, 0.25), score=0.5), case.under)
    _refused_beside_a_good_one(r, doubted, trusted, case.reason)


@pytest.mark.parametrize("case", POSE_LIMITS, ids=_limit_id)
def test_a_pose_limit_off_takes_the_doubted_target(rig, case):
    r = rig({case.limit: None})
    r.send(targets=[case.on(target(id=0), case.over)])
    assert wait_until(lambda: r.events_of("executed")), r.events
    assert r.client.counters[case.reason] == 0


@pytest.mark.parametrize("case", POSE_LIMITS, ids=_limit_id)
def test_a_target_at_a_pose_limit_is_taken(rig, case):
    r = rig({case.limit: case.other_limit})
    r.send(targets=[case.on(target(id=0), case.other_limit)])
    assert wait_until(lambda: r.events_of("executed")), r.events


def test_arm_state_is_published_with_the_tcp_pose(rig):
    r = rig()
    state = validate(r.states[-1], "harvestd.arm_state/1")
    np.testing.assert_allclose(state["tcp_pose"]["position"], r.arm.home.position, atol=1e-9)
    assert len(state["joints_rad"]) == 6 and state["moving"] is False


def test_eye_in_hand_uses_the_arm_pose_at_capture(rig):
    # Camera on the tool, looking along the tool z (down at home): hand-eye = identity
    # but 10 cm along tool z. A target 15 cm in front lands 25 cm below the TCP.
    T_tool_camera = np.eye(4)
    T_tool_camera[2, 3] = 0.10
    r = rig({"T_tool_camera": [float(v) for v in T_tool_camera.reshape(16)]})
    r.send(T_base_frame=None, targets=[target(action_point=(0.0, 0.0, 0.15))])
    assert wait_until(lambda: r.events_of("executed")), r.events
    (accepted,) = r.events_of("accepted")
    assert accepted["target"]["frame_source"] == "eye_in_hand"
    np.testing.assert_allclose(r.movels()[1].pose.position, [0.0, 0.45, 0.10], atol=1e-6)


def _looking(t: dict, eyes=((0.0, 0.0, 0.0),)) -> dict:
    """An unseen-stem target with the look_again pose the pipeline gives it (camera frame:
    the camera looks straight down, so up is -z)."""
    from pipeline.plan import look_again_pose
    from pipeline.target import _pose_dict

    _unseen(t)
    t["look_again"] = _pose_dict(
        look_again_pose(np.array(t["action_point"]), np.array(eyes), (0.0, 0.0, -1.0))
    )
    return t


def _hand_eye() -> dict:
    T_tool_camera = np.eye(4)
    T_tool_camera[2, 3] = 0.10  # the camera 10 cm along the tool's z
    return {"T_tool_camera": [float(v) for v in T_tool_camera.reshape(16)], "look_again": True}


def test_a_message_whose_stems_were_not_seen_sends_the_camera_to_look_again_once(rig):
    from scipy.spatial.transform import Rotation

    r = rig({**_hand_eye(), "look_again_dwell_s": 0.05})
    t = _looking(target(id=0, action_point=(0.0, 0.0, 0.25)))
    r.send(seq=3, targets=[t])
    assert wait_until(lambda: r.events_of("looked")), r.events
    (look,) = r.events_of("look_again")
    assert look["target"]["id"] == 0 and look["target"]["seq"] == 3
    (move,) = r.movels()
    # where the camera should be, in base, and the tool 10 cm behind it along its z
    view = np.eye(4)
    view[:3, :3] = Rotation.from_quat(t["look_again"]["quaternion_xyzw"]).as_matrix()
    view[:3, 3] = t["look_again"]["position"]
    cam = T_CAM @ view
    np.testing.assert_allclose(move.pose.position, cam[:3, 3] - 0.10 * cam[:3, 2], atol=1e-9)
    np.testing.assert_allclose(move.pose.rotation, cam[:3, :3], atol=1e-9)
    np.testing.assert_allclose(look["poses"][0]["position"], move.pose.position, atol=1e-9)
    C = np.array([0.0, 0.45, 0.15])  # the target in base: the camera 45 deg above it, looking at it
    np.testing.assert_allclose(cam[:3, 2], (C - cam[:3, 3]) / np.linalg.norm(C - cam[:3, 3]), atol=1e-9)
    assert math.degrees(math.asin((cam[2, 3] - C[2]) / np.linalg.norm(cam[:3, 3] - C))) == pytest.approx(45.0)
    for e in r.events:
        validate(e, "harvestd.arm_event/1")
    # the same place again: looked at already, so the message is refused as without it
    r.send(seq=4, targets=[_looking(target(id=0, action_point=(0.0, 0.0, 0.25)))])
    assert wait_until(lambda: r.events_of("rejected", "stem_unseen")), r.events
    # a target without a look_again pose is refused too
    r.send(seq=5, targets=[_unseen(target(id=0, action_point=(0.1, 0.0, 0.25)))])
    assert wait_until(lambda: len(r.events_of("rejected", "stem_unseen")) == 2), r.events
    c = r.client.counters
    assert (c["look_again"], c["looked"], c["moves"], c["stem_unseen"], c["accepted"]) == (1, 1, 1, 2, 0)
    assert len(r.movels()) == 1
    assert_every_message_counted(c)


def test_a_look_again_outside_the_workspace_or_with_a_broken_pose_is_a_refusal_with_no_motion(rig):
    r = rig({**_hand_eye(), "workspace": {"min": [-0.4, 0.15, -0.1], "max": [0.2, 0.75, 0.45]}})
    r.send(targets=[_looking(target(id=0, action_point=(0.0, 0.0, 0.25)))])  # its tool at x 0.25
    assert wait_until(lambda: r.events_of("rejected", "stem_unseen")), r.events
    broken = _looking(target(id=0, action_point=(-0.1, 0.0, 0.25)))
    broken["look_again"]["quaternion_xyzw"] = [0.0, 0.0, 0.0, 0.0]  # no rotation at all
    r.send(seq=1, targets=[broken])
    assert wait_until(lambda: len(r.events_of("rejected", "stem_unseen")) == 2), r.events
    assert not r.movels() and r.client.counters["look_again"] == 0
    assert_every_message_counted(r.client.counters)


def test_a_stop_while_the_camera_looks_again_aborts_the_look(rig):
    r = rig({**_hand_eye(), "look_again_dwell_s": 5.0})
    r.send(targets=[_looking(target(id=0, action_point=(0.0, 0.0, 0.25)))])
    assert wait_until(lambda: r.movels() and r.movels()[0].outcome == "reached"), r.events
    t0 = time.monotonic()
    r.client.stop()
    assert time.monotonic() - t0 < 4.0  # the dwell does not hold the stop up
    assert wait_until(lambda: r.events_of("aborted")), r.events
    (aborted,) = r.events_of("aborted")
    assert aborted["reason"] == "shutdown" and aborted["target"]["at"] == "look_again"
    assert not r.events_of("looked") and r.client.counters["looked"] == 0


def test_look_again_needs_the_hand_eye_calibration():
    with pytest.raises(ValueError, match="look_again needs T_tool_camera"):
        parse({"arm_client": {"look_again": True}})


def test_an_idle_arm_goes_back_to_its_observe_pose_once_and_after_a_pick_again(rig):
    observe = [0.10, 0.40, 0.30, math.pi, 0.0, 0.0]
    r = rig({"observe_pose": observe, "observe_idle_s": 0.3})
    # (its first event may go out before the test's subscriber is known: count instead)
    assert wait_until(lambda: r.client.counters["observe"] == 1 and r.movels(), timeout_s=5.0)
    there = Pose.from_ur(observe)
    (back,) = r.movels()  # from home, where it started, with nothing to do
    np.testing.assert_allclose(back.pose.position, there.position, atol=1e-12)
    np.testing.assert_allclose(back.pose.rotation, there.rotation, atol=1e-12)
    assert wait_until(lambda: r.movels()[0].outcome == "reached")
    time.sleep(0.8)  # standing there: it does not go again
    assert len(r.movels()) == 1 and r.client.counters["observe"] == 1

    r.send(seq=5)
    assert wait_until(lambda: r.events_of("executed"))
    assert wait_until(lambda: r.client.counters["observe"] == 2 and len(r.movels()) == 5, timeout_s=5.0)
    moves = r.movels()
    assert len(moves) == 1 + 3 + 1  # the return, pre-approach -> approach -> retreat, the return
    np.testing.assert_allclose(moves[-1].pose.position, there.position, atol=1e-12)
    # the return after the pick is announced after the pick's events (the first return's
    # event may already be here: wait for the order, not for an observe event)

    def order() -> list[str]:
        return [e["event"] for e in r.events if e["event"] in ("accepted", "executed", "observe")]

    assert wait_until(lambda: order()[-3:] == ["accepted", "executed", "observe"]), order()
    event = r.events_of("observe")[-1]
    validate(event, "harvestd.arm_event/1")
    assert event["target"] is None and [p["name"] for p in event["poses"]] == ["observe"]
    np.testing.assert_allclose(event["poses"][0]["position"], there.position, atol=1e-9)
    assert_every_message_counted(r.client.counters)


def test_an_observe_return_the_checks_refuse_is_tried_again_only_after_another_idle_spell(rig):
    # the arm stands above the workspace: no move from there is commanded
    r = rig(
        {"observe_pose": [0.0, 0.45, 0.35, math.pi, 0.0, 0.0], "observe_idle_s": 0.3},
        home=[0.0, 0.45, 0.6, math.pi, 0.0, 0.0],
    )
    assert wait_until(lambda: r.client.counters["observe"] >= 2, timeout_s=5.0), r.client.counters
    before = r.client.counters["observe"]
    time.sleep(0.9)

    c: dict = {}

    def settled() -> bool:  # a try counts observe, then aborted: not read between the two
        c.update(r.client.counters)
        return c["aborted"] == c["observe"]

    wait_until(settled, timeout_s=1.0)
    assert c["observe"] - before <= 4, c  # one try an idle spell (0.3 s), not a busy loop
    assert r.movels() == [] and c["aborted"] == c["observe"]
    aborted = r.events_of("aborted")
    assert aborted
    assert all(e["reason"] == "out_of_workspace" and e["target"]["at"] == "observe" for e in aborted)


def test_an_arm_already_at_its_observe_pose_does_not_move(rig):
    r = rig({"observe_pose": list(MockArm().home.to_ur()), "observe_idle_s": 0.2})
    time.sleep(1.0)
    assert r.movels() == [] and not r.events_of("observe") and r.client.counters["observe"] == 0


@pytest.mark.parametrize(
    "observe, words",
    [([0.0, 0.45, 0.35], "6 finite numbers"), ([0.0, 0.45, 0.9, math.pi, 0.0, 0.0], "outside the workspace")],
)
def test_an_observe_pose_must_be_a_pose_inside_the_workspace(observe, words):
    with pytest.raises(ValueError, match=words):
        parse({"arm_client": {"observe_pose": observe}})


def test_only_configured_cameras_are_consumed(rig):
    r = rig({"cameras": ["left"]})
    r.send(camera="left", seq=1)
    assert wait_until(lambda: r.events_of("executed"))
    # Nobody subscribes to "right": Zenoh does not even deliver it to the client.
    r.send(camera="right", seq=2, wait=False)
    r.send(camera="left", seq=3, targets=[target(id=0, action_point=(0.1, 0.0, 0.25))])  # another shoot
    assert wait_until(lambda: len(r.events_of("executed")) == 2)
    assert r.client.counters["received"] == 2
    assert [e["target"]["seq"] for e in r.events_of("accepted")] == [1, 3]
    assert r.client.keys == [targets_key(r.robot, "left")]


# -- rejections: each its own counted reason, and no motion ----------------------------


def _bad_json(r: Rig) -> None:
    r.send_raw(b"{not json")


def _bad_schema(r: Rig) -> None:
    msg = targets_message(robot=r.robot, camera=CAMERA)
    del msg["frame_id"]
    r.send_raw(__import__("json").dumps(msg).encode())


def _non_rigid_transform(r: Rig) -> None:
    r.send(T_base_frame=np.diag([2.0, 2.0, 2.0, 1.0]))


def _stale(r: Rig) -> None:
    r.send(host_stamp_ns=time.time_ns() - 10_000_000_000)


def _from_the_future(r: Rig) -> None:
    r.send(host_stamp_ns=time.time_ns() + 10_000_000_000)


def _out_of_workspace(r: Rig) -> None:
    r.send(targets=[target(action_point=(0.0, 0.0, 0.80)), target(id=1, action_point=(1.0, 0.0, 0.25))])


def _nan_target(r: Rig) -> None:
    # json.dumps(allow_nan=True) writes NaN, which Python's json reads back and the
    # schema takes for a number: the client must still never plan with it.
    msg = targets_message(robot=r.robot, camera=CAMERA, T_base_frame=T_CAM)
    msg["targets"][0]["action_point"] = [math.nan, 0.0, 0.25]
    r.send_raw(__import__("json").dumps(msg).encode())


def _no_transform(r: Rig) -> None:
    r.send(T_base_frame=None)


@pytest.mark.parametrize(
    "send, reason",
    [
        (_bad_json, "malformed"),
        (_bad_schema, "malformed"),
        (_non_rigid_transform, "malformed"),
        (_stale, "stale"),
        (_from_the_future, "clock_skew"),
        (_out_of_workspace, "out_of_workspace"),
        (_nan_target, "invalid_target"),
        (_no_transform, "no_transform"),
    ],
)
def test_unusable_messages_are_rejected_with_their_reason_and_no_motion(rig, send, reason):
    r = rig()
    send(r)
    assert wait_until(lambda: r.events_of("rejected", reason)), r.events
    assert r.arm.commands == []
    c = r.client.counters
    assert c[reason] == 1 and c["received"] == 1 and c["accepted"] == 0
    assert_every_message_counted(c)


def test_an_empty_message_is_counted_without_an_event(rig):
    r = rig()
    r.send(targets=[])
    assert wait_until(lambda: r.client.counters["empty"] == 1)
    r.send(seq=1)  # events are ordered: once this one is out, none came for the empty one
    assert wait_until(lambda: r.events_of("executed"))
    assert [e["event"] for e in r.events] == ["accepted", "executed"]


# -- while moving ----------------------------------------------------------------------


def test_messages_while_busy_are_counted_with_one_event_and_keep_the_watchdog_fed(rig):
    # ~2 s of motion, watchdog at 0.6 s: only the fresh messages keep it from tripping.
    r = rig({"input_timeout_s": 0.6}, time_scale=0.8)
    r.send(seq=0)
    assert wait_until(lambda: r.events_of("accepted"))
    seq = 1
    while not (r.events_of("executed") or r.events_of("aborted")) and seq < 200:
        r.send(seq=seq, idle=False)
        seq += 1
        time.sleep(0.05)
    c = r.client.counters
    assert r.events_of("executed") and not r.events_of("aborted"), (c, r.events)
    assert c["busy"] >= 2 and c["inputs_stale"] == 0, c
    # A message sent after the arm finished but before the event reached us may start
    # a second execution: at most one busy event per accepted target, not one per message.
    busy_events = len(r.events_of("rejected", "busy"))
    assert 1 <= busy_events <= c["accepted"] and busy_events < c["busy"], c
    assert [m.outcome for m in r.movels()[:3]] == ["reached"] * 3


def test_the_watchdog_stops_a_moving_arm_when_inputs_go_stale(rig):
    # One message, then silence: a 1 s move must be stopped after ~0.3 s.
    r = rig({"input_timeout_s": 0.3}, time_scale=1.0)
    r.send()
    assert wait_until(lambda: r.events_of("aborted"), timeout_s=5.0), r.events
    (aborted,) = r.events_of("aborted")
    assert aborted["reason"] == "inputs_stale" and aborted["target"]["at"] == "pre_approach"
    kinds = [(c.kind, c.outcome) for c in r.arm.commands]
    assert kinds[0] == ("movel", "stopped") and ("stop", "issued") in kinds
    assert not r.arm.read_state().moving
    assert len(r.movels()) == 1  # approach and retreat never commanded
    c = r.client.counters
    assert (c["inputs_stale"], c["aborted"], c["executed"]) == (1, 1, 0)


def test_a_driver_error_during_a_move_aborts(rig, monkeypatch):
    r = rig()

    def broken(*_a: Any) -> bool:
        raise DriverError("arm: protective stop")

    monkeypatch.setattr(r.arm, "_move_linear", broken)
    r.send()
    assert wait_until(lambda: r.events_of("aborted", "arm_error")), r.events
    assert r.client.counters["aborted"] == 1


# -- shutdown --------------------------------------------------------------------------


def test_stop_commands_a_stop_and_publishes_stopped(rig):
    r = rig()
    r.client.stop()
    assert any(c.kind == "stop" for c in r.arm.commands)
    assert wait_until(lambda: r.events_of("stopped")), r.events
    assert not r.arm.is_open
    r.client.stop()  # idempotent
    assert r.client.summary()["state"] == "stopped"
    assert len(r.events_of("stopped")) == 1


def test_stop_during_a_move_stops_the_arm_and_aborts_the_target(rig):
    r = rig(time_scale=1.0)
    r.send()
    assert wait_until(lambda: r.arm.read_state().moving)
    r.client.stop()
    assert r.movels()[0].outcome == "stopped" and len(r.movels()) == 1
    assert wait_until(lambda: r.events_of("stopped"))
    assert r.events_of("aborted", "shutdown")
    assert [e["event"] for e in r.events][-2:] == ["aborted", "stopped"]


def test_summary_reports_state_and_counters(rig):
    r = rig()
    r.send()
    assert wait_until(lambda: r.events_of("executed"))
    # the worker leaves "executing" just after it publishes the event
    assert wait_until(lambda: r.client.summary()["state"] == "running")
    s = r.client.summary()
    assert s["counters"]["executed"] == 1
    assert s["last_event"]["event"] == "executed" and s["arm"]["type"] == "mock"
