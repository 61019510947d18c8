"""The perception service on a real Zenoh bus, read by an independent subscriber.

The end-to-end tests use the simulated camera and the real pipeline. The policy tests
(newest frame, old frames, errors) use a small clocked camera model written here: it
implements the same ``RGBDCamera`` interface and lets a test fix the frame rate and
the faults exactly, and a pipeline stand-in with the real ``process`` signature whose
speed the test controls.
"""

from __future__ import annotations

import dataclasses
import json
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from importlib import resources
from typing import Any

import jsonschema
import numpy as np
import pytest

import drivers
from drivers.errors import DeviceDisconnected, DeviceNotFound, FrameTimeout
from drivers.interfaces import RGBDCamera
from drivers.types import Intrinsics, RGBDFrame
from pipeline.target import FrameResult
from service.bus import Bus, arm_events_key
from service.config import Config, ZenohSection, parse
from service.runner import COUNTERS, NewestFrame, PerceptionService, node_name

ROBOT = "testbot"
CAM = "cam0"


def make_cfg(
    listener: ZenohSection,
    camera: dict[str, Any] | None = None,
    arm_client: dict[str, Any] | None = None,
    **service: Any,
) -> Config:
    base = {
        "robot": ROBOT,
        "arm_client": arm_client or {},
        "camera": camera or {"name": CAM, "type": "tick"},
        "service": {
            "read_timeout_s": 0.2,
            "status_period_s": 0.1,
            "max_frame_age_s": 0.5,
            "reconnect": {"initial_s": 0.02, "max_s": 0.1, "factor": 2.0},
            **service,
        },
    }
    return parse(base).model_copy(update={"zenoh": listener})


class TickCamera(RGBDCamera):
    """A camera that delivers a small blank frame every ``1/fps`` seconds.

    ``host_age_s`` back-dates the host receive stamp (a driver handing over frames
    late); ``timeout_every`` makes every n-th read raise ``FrameTimeout``;
    ``repeat_every`` hands back the previous frame on every n-th read (a driver bug);
    ``open_failures`` makes the first opens raise ``DeviceNotFound``.
    """

    type_name = "tick"

    def __init__(
        self,
        name: str = "tick",
        fps: float = 100.0,
        host_age_s: float = 0.0,
        timeout_every: int = 0,
        repeat_every: int = 0,
        open_failures: int = 0,
        raise_every: int = 0,
    ) -> None:
        super().__init__(name)
        self.period_s = 1.0 / fps
        self.host_age_ns = int(host_age_s * 1e9)
        self.timeout_every = timeout_every
        self.repeat_every = repeat_every
        self.raise_every = raise_every
        self.open_failures_left = open_failures
        self.opens = 0
        self.open_attempts_s: list[float] = []  # monotonic time of every open()
        self.reads = 0
        self.seq = 0
        self._next = 0.0
        self._last: RGBDFrame | None = None
        self.K = Intrinsics(32, 24, 30.0, 30.0, 15.5, 11.5)

    def _do_open(self) -> None:
        self.open_attempts_s.append(time.monotonic())
        if self.open_failures_left > 0:
            self.open_failures_left -= 1
            raise DeviceNotFound(f"{self.name}: no tick camera plugged in (test)")
        self.opens += 1
        self._next = time.monotonic()

    def _do_close(self) -> None:
        pass

    def _read(self, timeout_s: float) -> RGBDFrame:
        self.reads += 1
        if self.timeout_every and self.reads % self.timeout_every == 0:
            time.sleep(min(timeout_s, 0.01))
            raise FrameTimeout(f"{self.name}: no frame within {timeout_s} s (test)")
        if self.raise_every and self.reads % self.raise_every == 0:
            raise RuntimeError("driver bug (test)")
        if self.repeat_every and self._last is not None and self.reads % self.repeat_every == 0:
            return self._last
        self._next += self.period_s
        time.sleep(max(0.0, self._next - time.monotonic()))
        self.seq += 1
        frame = RGBDFrame(
            color=np.zeros((24, 32, 3), np.uint8),
            depth=np.zeros((24, 32), np.uint16),
            depth_scale=1e-3,
            intrinsics=self.K,
            stamp_ns=time.monotonic_ns(),
            host_stamp_ns=time.time_ns() - self.host_age_ns,
            seq=self.seq,
            frame_id="tick_optical_frame",
        )
        self._last = frame
        return frame


class StandInPipeline:
    """``process(frame) -> FrameResult`` taking ``delay_s``; raises on chosen frames."""

    def __init__(self, delay_s: float = 0.0, fail_if=lambda frame: False, camera=None) -> None:
        self.delay_s = delay_s
        self.fail_if = fail_if
        self.camera = camera
        self.seen: list[int] = []
        #: how many frames the camera had made beyond the one handed to the pipeline
        self.behind: list[int] = []

    def process(self, frame: RGBDFrame) -> FrameResult:
        self.seen.append(frame.seq)
        if self.camera is not None:
            self.behind.append(self.camera.seq - frame.seq)
        time.sleep(self.delay_s)
        if self.fail_if(frame):
            raise ValueError(f"cannot segment frame {frame.seq} (test)")
        return FrameResult.empty_for(frame, "tea")


@contextmanager
def running(cfg: Config, camera: RGBDCamera, pipeline) -> Iterator[PerceptionService]:
    with Bus(cfg.zenoh, cfg.robot, node_name(cfg.camera.name)) as bus:
        service = PerceptionService(cfg, bus, camera, pipeline)
        service.start()
        try:
            yield service
        finally:
            service.stop()


def status_with(sub, pred, timeout_s: float = 10.0) -> dict[str, Any]:
    found: list[dict[str, Any]] = []

    def check(msgs: list[dict[str, Any]]) -> bool:
        found[:] = [m for m in msgs if m["schema"] == "harvestd.status/1" and pred(m)]
        return bool(found)

    assert sub.wait_for(check, timeout_s, "/status"), "no status message matched in time"
    return found[0]


def assert_counters_add_up(c: dict[str, int]) -> None:
    accounted = (
        c["frames_processed"]
        + c["frames_dropped_stale"]
        + c["frames_dropped_old"]
        + c["pipeline_errors"]
        + c["publish_errors"]
    )
    assert c["frames_captured"] == accounted, c


def targets_key_of(robot: str = ROBOT, camera: str = CAM) -> str:
    return f"harvestd/{robot}/{camera}/targets"


# -- the mailbox ---------------------------------------------------------------------------


def test_newest_frame_mailbox_keeps_only_the_newest_and_reports_overwrites():
    box = NewestFrame()
    cam = TickCamera(fps=1000)
    cam.open()
    f1, f2 = cam.read(), cam.read()
    assert box.put(f1) is False
    assert box.put(f2) is True  # f1 was never taken
    assert box.take(0.01) is f2
    assert box.take(0.01) is None  # taking empties it: a frame is handed out once


# -- end to end with the simulated camera and the real pipeline -----------------------------


def sim_camera_section(**over: Any) -> dict[str, Any]:
    return {
        "name": CAM,
        "type": "sim",
        "profile": "tea",
        "seed": 3,
        "width": 424,
        "height": 240,
        "fps": 15.0,
        **over,
    }


def test_targets_reach_an_independent_zenoh_subscriber_and_follow_the_json_schema(
    zenoh_pair, plain_subscriber
):
    from pipeline.core import Pipeline

    listener, _ = zenoh_pair
    cfg = make_cfg(listener, camera=sim_camera_section())
    schema = json.loads(
        resources.files("service").joinpath("schemas", "targets.schema.json").read_text()
    )
    validator = jsonschema.Draft202012Validator(schema)
    sub = plain_subscriber(listener.listen, f"harvestd/{ROBOT}/**")
    camera = drivers.create("camera", cfg.camera.params(), name=cfg.camera.name)
    pipeline = Pipeline(cfg.pipeline)
    with running(cfg, camera, pipeline) as service:
        got = sub.wait_for(
            lambda ms: sum(1 for m in ms if m["targets"]) >= 3, timeout_s=30.0, key_suffix="/targets"
        )
        summary = service.summary()
        dropped = pipeline.segmenter.duplicates_dropped
    assert got, f"no targets arrived; service said {summary}"
    messages = sub.messages("/targets")
    for msg in messages:
        validator.validate(msg)
        assert msg["robot"] == ROBOT and msg["camera"] == CAM
        assert msg["host_stamp_ns"] <= msg["publish_stamp_ns"]
    seqs = [m["seq"] for m in messages]
    assert seqs == sorted(set(seqs)), "a frame was published twice or out of order"
    with_targets = [m for m in messages if m["targets"]]
    t = with_targets[0]["targets"][0]
    assert t["class"].startswith("tea_")
    assert 0.05 < t["action_point"][2] < 0.6  # in front of the camera, metres
    assert summary["state"] == "running"
    # the bundled model lets some shoots of this row through twice; the segmenter's mask
    # NMS drops them and the status counts them (read between frames: one frame's worth apart)
    assert dropped > 0
    assert dropped - 20 <= summary["counters"]["masks_duplicate"] <= dropped


class FlakyCamera(RGBDCamera):
    """The simulated camera with a cable that comes loose once: after ``good_reads``
    frames every read raises ``DeviceDisconnected`` and the next ``refusals`` opens
    raise ``DeviceNotFound``; then it works again."""

    type_name = "flaky"

    def __init__(self, name: str = "flaky", good_reads: int = 5, refusals: int = 3, **sim) -> None:
        super().__init__(name)
        self.inner = drivers.create("camera", {"type": "sim", **sim}, name=name)
        self.good_reads = good_reads
        self.refusals = refusals
        self.reads = 0
        self.broken = False
        self.last_seq_before_break: int | None = None

    def _do_open(self) -> None:
        if self.broken and self.refusals > 0:
            self.refusals -= 1
            raise DeviceNotFound(f"{self.name}: not on the bus (test)")
        self.broken = False
        self.inner.open()

    def _do_close(self) -> None:
        self.inner.close()

    def _read(self, timeout_s: float) -> RGBDFrame:
        self.reads += 1
        if self.reads == self.good_reads + 1 and self.last_seq_before_break is None:
            self.broken = True
            self.last_seq_before_break = self.reads
            raise DeviceDisconnected(f"{self.name}: USB link lost (test)")
        return self.inner.read(timeout_s)


@pytest.mark.parametrize("capture", ["continuous", "on_demand"])
def test_a_camera_that_disconnects_is_reopened_with_backoff_and_frames_resume(
    zenoh_pair, plain_subscriber, capture
):
    drivers.register("camera", "flaky", FlakyCamera)
    listener, _ = zenoh_pair
    section = {"name": CAM, "type": "flaky", "good_reads": 5, "refusals": 3, "seed": 1}
    section.update({"width": 424, "height": 240, "fps": 30.0})
    cfg = make_cfg(listener, camera=section, capture=capture)
    sub = plain_subscriber(listener.listen, f"harvestd/{ROBOT}/**")
    camera = drivers.create("camera", cfg.camera.params(), name=cfg.camera.name)
    pipeline = StandInPipeline()
    with running(cfg, camera, pipeline) as service:
        reconnecting = status_with(sub, lambda m: m["state"] == "reconnecting")
        resumed = status_with(
            sub, lambda m: m["state"] == "running" and m["counters"]["reconnects"] == 1
        )
        processed_then = resumed["counters"]["frames_processed"]
        assert sub.wait_for(
            lambda ms: any(
                m["counters"]["frames_processed"] > processed_then + 5 for m in ms
            ),
            10.0,
            "/status",
        ), "frames did not resume after the reconnect"
    final = service.summary()["counters"]
    assert "USB link lost" in reconnecting["error"]
    assert final["disconnects"] == 1
    assert final["open_failures"] == 3  # every refused reopen was retried
    assert final["reconnects"] == 1
    assert_counters_add_up(final)
    assert service.state == "stopped"
    seqs = [m["seq"] for m in sub.messages("/targets")]
    assert len(seqs) == len(set(seqs)), "a frame was published twice across the reconnect"


# -- the newest-frame policy and the fault paths ------------------------------------------------


def test_a_slow_pipeline_gets_the_newest_frame_and_stale_ones_are_counted(
    zenoh_pair, plain_subscriber
):
    listener, _ = zenoh_pair
    cfg = make_cfg(listener)
    sub = plain_subscriber(listener.listen, f"harvestd/{ROBOT}/**")
    camera = TickCamera(fps=100)
    pipeline = StandInPipeline(delay_s=0.04, camera=camera)  # 25 Hz against a 100 Hz camera
    with running(cfg, camera, pipeline) as service:
        assert sub.wait_for(lambda ms: len(ms) >= 10, 10.0, "/targets")
    counters = service.summary()["counters"]
    seqs = [m["seq"] for m in sub.messages("/targets")]
    assert seqs == sorted(set(seqs)), "published twice or out of order"
    assert pipeline.seen == sorted(set(pipeline.seen)), "the pipeline saw a frame twice"
    # Newest first: the pipeline skips the frames that arrived while it worked and
    # gets the one the camera delivered last (at most one more may be on its way).
    assert np.median(np.diff(pipeline.seen)) >= 2, pipeline.seen
    assert np.median(pipeline.behind) <= 1, pipeline.behind
    assert counters["frames_dropped_stale"] > 0
    assert counters["frames_dropped_stale"] >= counters["frames_captured"] // 2
    assert counters["frames_processed"] == len(pipeline.seen)
    assert_counters_add_up(counters)


def test_a_camera_that_makes_its_frames_on_read_is_read_on_demand(zenoh_pair):
    """The simulator in real time renders and adds its noise in ``read()``: read
    continuously, most of that work is for frames the pipeline drops, on the CPU the
    pipeline needs. With ``capture: auto`` it is read once per frame the pipeline
    takes; the frame is still the one due at that moment (the camera skips, and
    counts, the ones nobody read). ``continuous`` keeps the newest-frame policy."""
    listener, _ = zenoh_pair
    section = sim_camera_section(fps=100.0, scene={"n_shoots": 3, "n_old_leaves": 20, "n_branches": 2})
    for mode in ("auto", "continuous", "on_demand"):
        cfg = make_cfg(listener, camera=section, capture=mode)
        camera = drivers.create("camera", cfg.camera.params(), name=cfg.camera.name)
        assert camera.made_on_read
        _ = camera.scene  # built before the clock starts
        pipeline = StandInPipeline(delay_s=0.05)  # 20 Hz against a 100 Hz camera
        with running(cfg, camera, pipeline) as service:
            deadline = time.monotonic() + 15.0
            while len(pipeline.seen) < 12 and time.monotonic() < deadline:
                time.sleep(0.02)
            device = service.summary()["device"]
        c, stream = service.summary()["counters"], camera.stream_counts
        assert len(pipeline.seen) >= 12, (mode, c)
        assert pipeline.seen == sorted(set(pipeline.seen)), mode
        assert_counters_add_up(c)
        assert stream["delivered"] == c["frames_captured"], (mode, stream, c)
        # either way the pipeline gets recent frames, not every frame in turn
        assert np.median(np.diff(pipeline.seen)) >= 3, (mode, pipeline.seen)
        if mode == "continuous":
            assert device["capture"] == "continuous"
            assert c["frames_dropped_stale"] >= c["frames_captured"] // 2, c
        else:
            assert device["capture"] == "on_demand"
            # one read per frame processed: at most the one in the mailbox at stop is left
            assert c["frames_dropped_stale"] <= 1, c
            assert c["frames_captured"] <= c["frames_processed"] + 1, c
            assert stream["overrun"] >= c["frames_processed"], stream  # the skipped ones


def test_a_streaming_camera_is_read_continuously_unless_on_demand_is_asked_for(zenoh_pair):
    listener, _ = zenoh_pair
    for mode, expected in (("auto", "continuous"), ("on_demand", "on_demand")):
        cfg = make_cfg(listener, capture=mode)
        camera = TickCamera(fps=200)
        assert not camera.made_on_read
        pipeline = StandInPipeline(delay_s=0.03)
        with running(cfg, camera, pipeline) as service:
            deadline = time.monotonic() + 10.0
            while len(pipeline.seen) < 10 and time.monotonic() < deadline:
                time.sleep(0.02)
            assert service.summary()["device"]["capture"] == expected
        c = service.summary()["counters"]
        assert len(pipeline.seen) >= 10 and camera.reads == c["frames_captured"], (mode, c)
        if expected == "continuous":
            assert c["frames_dropped_stale"] > c["frames_processed"], c
        else:
            assert c["frames_dropped_stale"] <= 1 and c["frames_captured"] <= c["frames_processed"] + 1, c


def test_frames_older_than_max_age_are_dropped_never_published(zenoh_pair, plain_subscriber):
    listener, _ = zenoh_pair
    cfg = make_cfg(listener, max_frame_age_s=0.5)
    sub = plain_subscriber(listener.listen, f"harvestd/{ROBOT}/**")
    pipeline = StandInPipeline()
    with running(cfg, TickCamera(fps=50, host_age_s=2.0), pipeline) as service:
        status_with(sub, lambda m: m["counters"]["frames_dropped_old"] >= 10)
    counters = service.summary()["counters"]
    assert sub.messages("/targets") == []
    assert pipeline.seen == []
    assert counters["frames_processed"] == 0
    assert_counters_add_up(counters)


def test_a_pipeline_exception_costs_one_frame_and_is_reported(zenoh_pair, plain_subscriber):
    listener, _ = zenoh_pair
    cfg = make_cfg(listener)
    sub = plain_subscriber(listener.listen, f"harvestd/{ROBOT}/**")
    pipeline = StandInPipeline(delay_s=0.005, fail_if=lambda f: f.seq % 2 == 1)
    with running(cfg, TickCamera(fps=50), pipeline) as service:
        bad = status_with(sub, lambda m: m["counters"]["pipeline_errors"] >= 3)
        assert sub.wait_for(lambda ms: len(ms) >= 3, 10.0, "/targets")
        assert service.state == "running"
    counters = service.summary()["counters"]
    assert bad["state"] == "running"
    assert "pipeline" in bad["error"] and "cannot segment" in bad["error"]
    assert all(m["seq"] % 2 == 0 for m in sub.messages("/targets"))
    assert counters["pipeline_errors"] > 0 and counters["frames_processed"] > 0
    assert_counters_add_up(counters)


def test_read_timeouts_are_counted_and_reading_goes_on(zenoh_pair, plain_subscriber):
    listener, _ = zenoh_pair
    cfg = make_cfg(listener)
    sub = plain_subscriber(listener.listen, f"harvestd/{ROBOT}/**")
    with running(cfg, TickCamera(fps=100, timeout_every=3), StandInPipeline()) as service:
        status = status_with(
            sub, lambda m: m["counters"]["read_timeouts"] >= 3 and m["error"] is not None
        )
        assert sub.wait_for(lambda ms: len(ms) >= 5, 10.0, "/targets")
    assert status["state"] == "running"
    assert "FrameTimeout" in status["error"]
    counters = service.summary()["counters"]
    assert counters["disconnects"] == 0 and counters["reconnects"] == 0
    assert_counters_add_up(counters)


def test_a_camera_missing_at_start_is_retried_until_it_appears(zenoh_pair, plain_subscriber):
    listener, _ = zenoh_pair
    cfg = make_cfg(listener)
    sub = plain_subscriber(listener.listen, f"harvestd/{ROBOT}/**")
    camera = TickCamera(fps=50, open_failures=3)
    with running(cfg, camera, StandInPipeline()) as service:
        assert sub.wait_for(lambda ms: len(ms) >= 3, 10.0, "/targets")
    counters = service.summary()["counters"]
    assert counters["open_failures"] == 3
    assert counters["reconnects"] == 0  # the first good open is a connect, not a reconnect
    assert camera.opens == 1


def test_reopen_attempts_back_off_exponentially_up_to_the_maximum(zenoh_pair, plain_subscriber):
    listener, _ = zenoh_pair
    cfg = make_cfg(listener, reconnect={"initial_s": 0.02, "factor": 2.0, "max_s": 0.1})
    sub = plain_subscriber(listener.listen, f"harvestd/{ROBOT}/**")
    camera = TickCamera(fps=50, open_failures=6)
    with running(cfg, camera, StandInPipeline()):
        assert sub.wait_for(lambda ms: len(ms) >= 1, 10.0, "/targets")
    intervals = np.diff(camera.open_attempts_s)
    expected = [0.02, 0.04, 0.08, 0.1, 0.1, 0.1]  # initial * factor**n, capped at max_s
    assert len(intervals) == len(expected)
    # A wait is never shorter than asked (how much longer depends on the machine).
    assert all(got >= want * 0.95 for got, want in zip(intervals, expected, strict=True)), intervals


def test_an_unexpected_driver_exception_means_reconnect_not_a_dead_service(
    zenoh_pair, plain_subscriber
):
    listener, _ = zenoh_pair
    cfg = make_cfg(listener)
    sub = plain_subscriber(listener.listen, f"harvestd/{ROBOT}/**")
    camera = TickCamera(fps=100, raise_every=10)
    with running(cfg, camera, StandInPipeline()) as service:
        status_with(sub, lambda m: m["counters"]["reconnects"] >= 2 and m["state"] == "running")
        assert all(t.is_alive() for t in service._threads)
    counters = service.summary()["counters"]
    assert counters["disconnects"] >= 2
    assert camera.opens == counters["reconnects"] + 1
    assert_counters_add_up(counters)


def test_a_frame_handed_out_twice_by_a_driver_is_never_published_twice(
    zenoh_pair, plain_subscriber
):
    listener, _ = zenoh_pair
    cfg = make_cfg(listener)
    sub = plain_subscriber(listener.listen, f"harvestd/{ROBOT}/**")
    pipeline = StandInPipeline()
    with running(cfg, TickCamera(fps=50, repeat_every=2), pipeline) as service:
        assert sub.wait_for(lambda ms: len(ms) >= 10, 10.0, "/targets")
    counters = service.summary()["counters"]
    assert counters["frames_repeated"] > 0
    assert pipeline.seen == sorted(set(pipeline.seen))
    seqs = [m["seq"] for m in sub.messages("/targets")]
    assert seqs == sorted(set(seqs))


def test_stop_publishes_stopping_then_a_final_stopped_status(zenoh_pair, plain_subscriber):
    listener, _ = zenoh_pair
    cfg = make_cfg(listener)
    sub = plain_subscriber(listener.listen, f"harvestd/{ROBOT}/{CAM}/status")
    camera = TickCamera(fps=50)
    with running(cfg, camera, StandInPipeline()) as service:
        status_with(sub, lambda m: m["state"] == "running")
        t0 = time.monotonic()
    stop_s = time.monotonic() - t0
    assert sub.wait_for(lambda ms: ms and ms[-1]["state"] == "stopped", 5.0)
    states = [m["state"] for m in sub.messages()]
    assert states.index("stopping") < states.index("stopped")
    assert states[-1] == "stopped" and states.count("stopped") == 1
    final = sub.messages()[-1]
    assert final["node"] == f"{CAM}-perception" and final["camera"] == CAM
    assert set(COUNTERS) <= set(final["counters"])
    assert_counters_add_up(final["counters"])
    assert not camera.is_open
    assert not any(t.is_alive() for t in threading.enumerate() if t.name.startswith(service.node))
    assert stop_s < 2.0


def test_status_messages_follow_their_schema_and_carry_rates_and_latency(
    zenoh_pair, plain_subscriber
):
    listener, _ = zenoh_pair
    cfg = make_cfg(listener)
    sub = plain_subscriber(listener.listen, f"harvestd/{ROBOT}/{CAM}/status")
    schema = json.loads(
        resources.files("service").joinpath("schemas", "status.schema.json").read_text()
    )
    with running(cfg, TickCamera(fps=50), StandInPipeline()):
        msg = status_with(
            sub,
            lambda m: m["latency_ms"]["capture_to_publish_p95"] is not None
            and m["rates_hz"]["process"] > 0,
        )
    jsonschema.Draft202012Validator(schema).validate(msg)
    assert msg["latency_ms"]["capture_to_publish_p50"] <= msg["latency_ms"]["capture_to_publish_p95"]
    assert msg["device"]["type"] == "tick"
    assert msg["rates_hz"]["capture"] > 0


@pytest.fixture(autouse=True)
def _tick_model():
    """The clocked camera, as a registered model like any other."""
    drivers.register("camera", "tick", TickCamera)


# -- where a frame's pose comes from (service.camera_pose) -------------------------------------


class RecordingPipeline(StandInPipeline):
    """The stand-in that keeps the frames it was handed (their poses are the point)."""

    def __init__(self) -> None:
        super().__init__()
        self.frames: list[RGBDFrame] = []

    def process(self, frame: RGBDFrame) -> FrameResult:
        self.frames.append(frame)
        return super().process(frame)


def _hand_eye() -> tuple[list[float], np.ndarray]:
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [180.0, 0.0, 30.0], degrees=True).as_matrix()
    T[:3, 3] = [0.01, -0.02, 0.10]
    return [float(v) for v in T.reshape(16)], T


def _tool_pose_at(t_ns: int, t0_ns: int) -> np.ndarray:
    """The moving arm of the test: 0.2 m/s along base x, turning 20 deg/s about z."""
    from scipy.spatial.transform import Rotation

    s = (t_ns - t0_ns) * 1e-9
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", 20.0 * s, degrees=True).as_matrix()
    T[:3, 3] = [0.2 * s, 0.45, 0.30]
    return T


def _state_msg(t_ns: int, T: np.ndarray, moving: bool = True) -> dict[str, Any]:
    """A ``harvestd.arm_state/1`` as the arm client publishes it (validated)."""
    from scipy.spatial.transform import Rotation

    from service.messages import validate

    msg = {
        "schema": "harvestd.arm_state/1",
        "robot": ROBOT,
        "stamp_ns": t_ns,
        "host_stamp_ns": t_ns,
        "tcp_pose": {
            "position": [float(v) for v in T[:3, 3]],
            "quaternion_xyzw": [float(v) for v in Rotation.from_matrix(T[:3, :3]).as_quat()],
        },
        "joints_rad": [0.0] * 6,
        "moving": moving,
    }
    return validate(msg, "harvestd.arm_state/1")


def test_eye_in_hand_frames_are_posed_from_the_arm_state_around_their_capture(zenoh_pair, plain_session):

    listener, _ = zenoh_pair
    hand_eye, T_tool_camera = _hand_eye()
    cfg = make_cfg(listener, None, {"T_tool_camera": hand_eye}, camera_pose="arm", camera_pose_max_gap_s=0.2)
    pub = plain_session(connect=listener.listen).declare_publisher(f"harvestd/{ROBOT}/arm/state")
    t0, stop = time.time_ns(), threading.Event()

    def publish_states() -> None:  # what the arm client publishes, every 20 ms, for at most 5 s
        for _ in range(250):
            if stop.is_set():
                return
            t = time.time_ns()
            pub.put(json.dumps(_state_msg(t, _tool_pose_at(t, t0))))
            time.sleep(0.02)

    feeder = threading.Thread(target=publish_states, daemon=True)
    feeder.start()
    pipeline = RecordingPipeline()
    try:
        with running(cfg, TickCamera(fps=20), pipeline) as service:
            deadline = time.monotonic() + 10.0
            while time.monotonic() < deadline:
                if sum(f.T_world_camera is not None for f in pipeline.frames) >= 10:
                    break
                time.sleep(0.05)
        c = service.summary()["counters"]
    finally:
        stop.set()
        feeder.join(2.0)
    posed = [f for f in pipeline.frames if f.T_world_camera is not None]
    assert len(posed) >= 10, c
    for f in posed:  # T_base_tool at the capture time (interpolated) x the hand-eye
        expected = _tool_pose_at(f.host_stamp_ns, t0) @ T_tool_camera
        np.testing.assert_allclose(f.T_world_camera[:3, 3], expected[:3, 3], atol=2e-4)  # 0.2 m/s: 1 ms
        np.testing.assert_allclose(f.T_world_camera[:3, :3], expected[:3, :3], atol=1e-3)
    # the frames before the first arm state went unposed, counted; none was lost
    assert c["frames_unposed"] == len(pipeline.frames) - len(posed)
    assert c["arm_states_invalid"] == 0
    assert_counters_add_up(c)


def test_a_frame_outside_the_arm_states_is_posed_only_while_the_arm_stands_still():
    hand_eye, T_tool_camera = _hand_eye()
    cfg = parse(
        {
            "robot": ROBOT,
            "arm_client": {"T_tool_camera": hand_eye},
            "service": {"camera_pose": "arm", "camera_pose_max_gap_s": 0.05},
        }
    )
    service = PerceptionService(cfg, None, TickCamera(), RecordingPipeline())  # not started: no bus
    cam = TickCamera(fps=1000)
    cam.open()
    frame = cam.read()
    at = lambda dt_s: dataclasses.replace(frame, host_stamp_ns=t + int(dt_s * 1e9))  # noqa: E731
    t, still = time.time_ns(), _tool_pose_at(0, 0)
    service._on_arm_state(_state_msg(t, still, moving=False), None)
    np.testing.assert_allclose(service._posed(at(0.01)).T_world_camera, still @ T_tool_camera)
    assert service._posed(at(0.2)).T_world_camera is None  # the last state is too old
    service._on_arm_state(_state_msg(t + 300_000_000, still, moving=True), None)
    assert service._posed(at(0.31)).T_world_camera is None  # moving: holding its last pose would lie
    assert service.counters["frames_unposed"] == 2
    service._on_arm_state({**_state_msg(t + 400_000_000, still), "robot": "other"}, None)
    assert service._arm_poses[-1][0] == t + 300_000_000  # another robot's arm is not ours
    zero_rotation = {"position": [0, 0, 0], "quaternion_xyzw": [0] * 4}
    broken = {**_state_msg(t + 500_000_000, still), "tcp_pose": zero_rotation}
    service._on_arm_state(broken, None)
    assert service.counters["arm_states_invalid"] == 1 and service._arm_poses[-1][0] == t + 300_000_000


class DriverPosedTickCamera(TickCamera):
    """A tick camera whose driver gives every frame a pose of its own (the identity)."""

    def _read(self, timeout_s: float) -> RGBDFrame:
        return dataclasses.replace(super()._read(timeout_s), T_world_camera=np.eye(4))


def test_without_arm_states_frames_go_unposed_counted_and_said(zenoh_pair, plain_subscriber):
    listener, _ = zenoh_pair
    hand_eye, _ = _hand_eye()
    cfg = make_cfg(listener, None, {"T_tool_camera": hand_eye}, camera_pose="arm", camera_pose_max_gap_s=0.05)
    sub = plain_subscriber(listener.listen, f"harvestd/{ROBOT}/**")
    pipeline = RecordingPipeline()
    # the driver's own pose is not used under camera_pose: arm -- no arm state, no pose
    with running(cfg, DriverPosedTickCamera(fps=20), pipeline):
        status = status_with(sub, lambda m: m["counters"]["frames_unposed"] >= 3)
        assert sub.wait_for(lambda ms: len(ms) >= 3, 5.0, "/targets")
    assert "unposed" in (status["error"] or "")
    assert all(f.T_world_camera is None for f in pipeline.frames)
    assert all(m["T_base_frame"] is None for m in sub.messages("/targets"))


def test_a_fixed_mount_poses_every_frame_with_t_base_camera(zenoh_pair, plain_subscriber):
    listener, _ = zenoh_pair
    mount, T = _hand_eye()
    cfg = make_cfg(listener, None, {"T_base_camera": mount}, camera_pose="fixed")
    sub = plain_subscriber(listener.listen, f"harvestd/{ROBOT}/**")
    with running(cfg, TickCamera(fps=20), RecordingPipeline()):
        assert sub.wait_for(lambda ms: len(ms) >= 3, 5.0, "/targets")
    for m in sub.messages("/targets"):
        np.testing.assert_allclose(np.reshape(m["T_base_frame"], (4, 4)), T, atol=1e-9)


@pytest.mark.parametrize("source, field", [("arm", "T_tool_camera"), ("fixed", "T_base_camera")])
def test_a_camera_pose_source_without_its_transform_is_a_config_error(source, field):
    from drivers.errors import ConfigError

    with pytest.raises(ConfigError, match=f"arm_client.{field}"):
        parse({"service": {"camera_pose": source}})


class ForgettingPipeline(StandInPipeline):
    """The stand-in with the pipeline's ``forget_views``: it notes how many frames it had
    been handed each time it was asked to forget."""

    def __init__(self) -> None:
        super().__init__()
        self.forgot_after: list[int] = []

    def forget_views(self) -> None:
        self.forgot_after.append(len(self.seen))


def _event_msg(event: str, robot: str = ROBOT) -> dict[str, Any]:
    from helpers_messages import arm_event_message

    return arm_event_message(event, robot, CAM)


@pytest.mark.parametrize("enabled", [True, False])
def test_an_executed_pick_makes_the_pipeline_forget_its_views_before_the_next_frame(zenoh_pair, enabled):
    listener, connector = zenoh_pair
    cfg = make_cfg(listener, None, None, forget_views_on_pick=enabled)
    pipeline = ForgettingPipeline()
    with (
        running(cfg, TickCamera(fps=30), pipeline) as service,
        Bus(connector, ROBOT, "arm-client") as arm_bus,
    ):
        events = arm_bus.publisher(arm_events_key(ROBOT))
        deadline = time.monotonic() + 10.0
        while len(pipeline.seen) < 3 and time.monotonic() < deadline:
            time.sleep(0.02)
        # where the service listens, the route is there before the first event goes out
        assert not enabled or events.wait_matched(5.0)
        for event in ("accepted", "look_again", "rejected"):  # none of these changes the scene
            events.put(_event_msg(event))
        events.put(_event_msg("executed", robot="another"))  # another robot's pick
        arm_bus.session.put(arm_events_key(ROBOT), b"{not json")
        events.put(_event_msg("executed"))
        time.sleep(0.5)
        seen_then = len(pipeline.seen)
        while len(pipeline.seen) < seen_then + 3 and time.monotonic() < deadline:
            time.sleep(0.02)
        c = service.summary()["counters"]
    assert len(pipeline.seen) >= seen_then + 3
    if enabled:
        # once, after the frames before the event, before the ones after it
        (after,) = pipeline.forgot_after
        assert 3 <= after <= seen_then and c["views_forgotten"] == 1
    else:
        assert pipeline.forgot_after == [] and c["views_forgotten"] == 0
    assert_counters_add_up(c)
