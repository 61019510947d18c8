"""Faults of the simulated camera, one by one, and the perception service with all of
them at once.

Each fault is checked against a twin camera without it (same seed, same frames
otherwise) and against its counter. The acceptance test runs 500 frames with every
fault on through ``PerceptionService`` with the real pipeline on a real Zenoh bus on
127.0.0.1, read by an independent subscriber, and accounts for every frame: generated
= published + taken by the faults + dropped by the service's newest-frame policy.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from helpers_sim import drain

import drivers
from drivers.errors import DeviceDisconnected, DeviceNotFound, FrameRejected
from service.bus import Bus, targets_key
from service.config import Config, parse
from service.runner import PerceptionService, node_name
from sim_drivers.camera import SimCamera
from sim_drivers.faults import TAKEN, depth_units_from_float

SMALL_SCENE = {"n_shoots": 4, "n_old_leaves": 60, "n_branches": 5}


def small_camera(**kw) -> SimCamera:
    args = {"realtime": False, "width": 424, "height": 240, "scene": SMALL_SCENE, "seed": 9, **kw}
    return SimCamera(**args)


def assert_stream_adds_up(cam: SimCamera) -> None:
    s = cam.stream_counts
    assert s["generated"] == s["delivered"] + cam.frames_taken_by_faults + s["overrun"], (s, cam.fault_counts)


# --------------------------------------------------------------------------- config


@pytest.mark.parametrize(
    ("faults", "field"),
    [
        ("drop", "camera.faults"),
        ({"drops": {}}, "camera.faults.drops"),
        ({"drop": {"prob": 1.5}}, "camera.faults.drop.prob"),
        ({"drop": {"rate": 0.1}}, "camera.faults.drop.rate"),
        ({"stall": {"duration_s": 0}}, "camera.faults.stall.duration_s"),
        ({"disconnect": {"at": 5}}, "camera.faults.disconnect.at"),
        ({"disconnect": {"at": [5, -1]}}, "camera.faults.disconnect.at[1]"),
        ({"zero_depth": {"patches": [3, 1]}}, "camera.faults.zero_depth.patches"),
        ({"nan_depth": {"reject_fraction": 0}}, "camera.faults.nan_depth.reject_fraction"),
        ({"exposure": {"gain": [2.0]}}, "camera.faults.exposure.gain"),
        ({"seed": -3}, "camera.faults.seed"),
    ],
)
def test_a_bad_fault_raises_config_error_naming_the_field(faults, field):
    with pytest.raises(drivers.ConfigError) as e:
        drivers.create("camera", {"type": "sim", "faults": faults})
    assert e.value.field == field
    assert "\n" not in str(e.value) and str(e.value).startswith(field + ": ")


def test_faults_are_off_by_default_and_an_empty_mapping_changes_nothing():
    plain, empty = small_camera(), small_camera(faults={})
    a, b = drain(plain, 5), drain(empty, 5)
    assert [f.seq for f in a["frames"]] == [0, 1, 2, 3, 4] and not a["errors"]
    for x, y in zip(a["frames"], b["frames"], strict=True):
        assert x.color.tobytes() == y.color.tobytes() and x.depth.tobytes() == y.depth.tobytes()
    assert not any(plain.fault_counts.values()) and plain.info()["faults"] == []
    assert_stream_adds_up(plain)


# --------------------------------------------------------------------------- stream faults


def test_dropped_frames_show_as_seq_gaps_and_are_counted():
    cam = small_camera(faults={"drop": {"prob": 0.3}})
    seqs = [f.seq for f in drain(cam, 20)["frames"]]
    missing = set(range(seqs[-1] + 1)) - set(seqs)
    assert missing and cam.fault_counts["dropped"] == len(missing)
    assert {s for s, kind in cam.fault_log if kind == "dropped"} == missing
    assert seqs == sorted(set(seqs))
    assert_stream_adds_up(cam)


def test_a_stall_longer_than_the_read_timeout_raises_frame_timeout_and_reading_goes_on():
    cam = small_camera(faults={"stall": {"prob": 0.2, "duration_s": 0.12}})
    t0 = time.monotonic()
    out = drain(cam, 15, timeout_s=0.05)
    counts = cam.fault_counts
    assert counts["stalls"] >= 1 and out["errors"]["FrameTimeout"] == counts["stall_timeouts"]
    assert counts["stall_timeouts"] >= 2 * counts["stalls"]  # 0.12 s: two 0.05 s reads time out
    assert counts["stalled"] == counts["stalls"]  # not realtime: each stall loses its own frame
    assert len(out["frames"]) == 15
    assert time.monotonic() - t0 >= 0.12 * counts["stalls"]
    assert_stream_adds_up(cam)


def test_a_disconnect_at_frame_k_refuses_reopening_until_it_is_back():
    cam = small_camera(faults={"disconnect": {"at": [3], "down_s": 0.3}})
    cam.open()
    assert [cam.read().seq for _ in range(3)] == [0, 1, 2]
    t_lost = time.monotonic()
    with pytest.raises(DeviceDisconnected, match="frame 3"):
        cam.read()
    with pytest.raises(DeviceDisconnected):
        cam.read()  # still gone; frames are not consumed meanwhile
    cam.close()
    with pytest.raises(DeviceNotFound, match="back in"):
        cam.open()
    while True:  # bounded by down_s: the loop ends once the camera is back
        try:
            cam.open()
            break
        except DeviceNotFound:
            assert time.monotonic() - t_lost < 2.0
            time.sleep(0.02)
    assert time.monotonic() - t_lost >= 0.3
    assert cam.read().seq == 4  # the frame of the disconnect is gone, the sequence goes on
    counts = cam.fault_counts
    assert counts["disconnected"] == 1 and counts["reopen_refused"] >= 1
    assert_stream_adds_up(cam)


def test_disconnects_at_a_rate_are_deterministic():
    kw = {"faults": {"disconnect": {"prob": 0.3, "down_s": 0.0}}}
    a, b = small_camera(**kw), small_camera(**kw)
    sa, sb = drain(a, 12), drain(b, 12)
    assert [f.seq for f in sa["frames"]] == [f.seq for f in sb["frames"]]
    assert a.fault_counts["disconnected"] == sa["errors"]["DeviceDisconnected"] >= 1


# --------------------------------------------------------------------------- content faults


def test_zero_depth_patches_only_remove_measurements():
    cam, twin = small_camera(faults={"zero_depth": {"prob": 1.0, "patches": [2, 2]}}), small_camera()
    f, g = cam.frame_at(0), twin.frame_at(0)
    changed = f.depth != g.depth
    assert changed.sum() > 50 and np.all(f.depth[changed] == 0)
    assert f.color.tobytes() == g.color.tobytes()
    drain(cam, 3)
    assert cam.fault_counts["zero_depth"] == 3


def test_a_driver_turns_float_nan_inf_and_negative_depth_into_no_measurement():
    d = np.array([[0.25, np.nan, np.inf], [-1.0, 0.0, 70.0]], dtype=np.float32)
    assert depth_units_from_float(d, 1e-3).tolist() == [[250, 0, 0], [0, 0, 0]]


def test_nan_patches_arrive_as_zeros_and_a_truncated_transfer_is_rejected():
    patches = {"nan_depth": {"prob": 1.0, "truncated_prob": 0.0, "patches": [2, 3]}}
    cam, twin = small_camera(faults=patches), small_camera()
    f, g = cam.frame_at(1), twin.frame_at(1)
    changed = f.depth != g.depth
    assert changed.sum() > 50 and np.all(f.depth[changed] == 0)
    drain(cam, 2)
    assert cam.fault_counts["nan_depth"] == 2 and cam.fault_counts["rejected"] == 0

    truncated = small_camera(faults={"nan_depth": {"prob": 1.0, "truncated_prob": 1.0}})
    truncated.open()
    with pytest.raises(FrameRejected, match="rejected: depth corrupt"):
        truncated.read()
    assert truncated.is_open  # one bad frame; the device is still there
    assert truncated.fault_counts["rejected"] == 1
    assert truncated.fault_log == [(0, "rejected")]
    view = truncated.frame_at(0)  # what the driver made of it: the tail rows hold nothing
    assert not view.depth[-1].any()


def test_an_exposure_jump_scales_the_colour_and_holds_for_its_frames():
    kw = {
        "path": {"type": "static"},
        "faults": {"exposure": {"prob": 0.15, "gain": [1.6, 1.6], "hold_frames": 3}},
    }
    cam, twin = small_camera(**kw), small_camera()
    ratios = []
    for seq in range(24):
        a, b = cam.frame_at(seq).color.astype(float), twin.frame_at(seq).color.astype(float)
        mid = (b > 20) & (b < 140)  # well exposed in the twin: not clipped when brightened
        ratios.append(a[mid].mean() / b[mid].mean())
    jumped = np.array(ratios) > 1.3
    assert 0 < jumped.sum() < 24
    assert all(abs(r - 1.6) < 0.1 for r, j in zip(ratios, jumped, strict=True) if j)
    assert all(abs(r - 1.0) < 0.02 for r, j in zip(ratios, jumped, strict=True) if not j)
    starts = np.flatnonzero(jumped & ~np.r_[False, jumped[:-1]])
    assert any(s + 3 <= 24 for s in starts)  # a jump whose hold fits in the run, to check
    assert all(jumped[s : s + 3].all() for s in starts if s + 3 <= 24)  # held for 3 frames


def test_one_fault_does_not_move_another():
    exposure = {"exposure": {"prob": 0.2}}
    alone = small_camera(faults=exposure)
    with_drops = small_camera(faults={**exposure, "drop": {"prob": 0.5}, "zero_depth": {"prob": 0.5}})
    a = [alone.frame_at(s).color.tobytes() for s in range(8)]
    b = [with_drops.frame_at(s).color.tobytes() for s in range(8)]
    assert a == b


# --------------------------------------------------------------------------- the service with every fault


ROBOT, CAM = "faultbot", "cam0"
N_FRAMES = 500
ALL_FAULTS = {
    "drop": {"prob": 0.03},
    "stall": {"prob": 0.006, "duration_s": 0.3},  # > read_timeout_s below
    "disconnect": {"at": [120, 330], "prob": 0.001, "down_s": 0.25},
    "zero_depth": {"prob": 0.05},
    "nan_depth": {"prob": 0.03, "truncated_prob": 0.3},
    "exposure": {"prob": 0.02},
}


def faulty_config(listener) -> Config:
    camera = {
        "name": CAM,
        "type": "sim",
        "seed": 5,
        "width": 424,
        "height": 240,
        "realtime": False,
        "n_frames": N_FRAMES,
        "scene": {"n_shoots": 6, "n_old_leaves": 80, "n_branches": 6},
        "path": {"type": "arc", "n_views": 4, "span_deg": 40, "pose_noise_m": 0.002, "pose_noise_deg": 0.3},
        "faults": ALL_FAULTS,
    }
    service = {
        "read_timeout_s": 0.2,
        "status_period_s": 0.2,
        "max_frame_age_s": 1.0,
        "reconnect": {"initial_s": 0.02, "max_s": 0.1, "factor": 2.0},
    }
    return parse({"robot": ROBOT, "camera": camera, "service": service}).model_copy(
        update={"zenoh": listener}
    )


def test_500_frames_with_every_fault_lose_only_what_the_faults_took(zenoh_pair, plain_subscriber):
    from pipeline.core import Pipeline

    listener, _ = zenoh_pair
    cfg = faulty_config(listener)
    sub = plain_subscriber(listener.listen, f"harvestd/{ROBOT}/**")
    camera = drivers.create("camera", cfg.camera.params(), name=cfg.camera.name)
    assert isinstance(camera, SimCamera)
    _ = camera.scene  # build the scene before the clock starts
    pipeline = Pipeline(cfg.pipeline)
    with Bus(cfg.zenoh, cfg.robot, node_name(CAM)) as bus:
        # puts before the subscriber is known are lost: wait until it is
        assert bus.publisher(targets_key(ROBOT, CAM)).wait_matched(10.0)
        service = PerceptionService(cfg, bus, camera, pipeline)
        service.start()
        try:
            deadline = time.monotonic() + 50.0
            while time.monotonic() < deadline:  # until the last frame is through
                c = service.summary()["counters"]
                done = (
                    c["frames_processed"]
                    + c["frames_dropped_stale"]
                    + c["frames_dropped_old"]
                    + c["pipeline_errors"]
                    + c["publish_errors"]
                )
                if camera.stream_counts["generated"] == N_FRAMES and done == c["frames_captured"]:
                    break
                time.sleep(0.05)
            alive = all(t.is_alive() for t in service._threads)
            statuses_before_stop = [m for m in sub.messages("/status")]
        finally:
            service.stop()
    c = service.summary()["counters"]
    stream, faults = camera.stream_counts, camera.fault_counts
    assert stream["generated"] == N_FRAMES, (stream, c)
    assert alive, "a service thread died"

    assert sub.wait_for(lambda ms: len(ms) >= c["frames_processed"], 5.0, "/targets")
    published = sub.messages("/targets")
    seqs = [m["seq"] for m in published]
    taken = {seq for seq, kind in camera.fault_log if kind in TAKEN}

    print(f"\n{N_FRAMES} frames: published {len(published)}, taken by faults {camera.frames_taken_by_faults}")
    print(f"  service {c}\n  faults {faults}\n  stream {stream}")
    # every frame is accounted for, and nothing else was lost
    assert len(published) == c["frames_processed"]
    service_dropped = c["frames_dropped_stale"] + c["frames_dropped_old"]
    assert N_FRAMES == len(published) + camera.frames_taken_by_faults + service_dropped, (c, faults)
    assert c["pipeline_errors"] == 0 and c["publish_errors"] == 0 and c["frames_repeated"] == 0
    assert stream["overrun"] == 0 and stream["delivered"] == c["frames_captured"]
    # no frame published twice, none of those the faults took, in order
    assert seqs == sorted(set(seqs)) and not taken & set(seqs) and max(seqs) < N_FRAMES
    # every fault struck, and the service saw each the way a real driver reports it
    for counter in ("dropped", "stalled", "disconnected", "rejected", "zero_depth", "nan_depth", "exposure"):
        assert faults[counter] > 0, f"no {counter} in 500 frames: {faults}"
    assert c["read_timeouts"] == faults["stall_timeouts"] > 0
    assert c["open_failures"] == faults["reopen_refused"] > 0
    assert c["frames_rejected"] == faults["rejected"]  # counted, the camera kept open
    assert c["disconnects"] == faults["disconnected"] + stream["ended"]
    assert c["disconnects"] - 1 <= c["reconnects"] <= c["disconnects"]  # stopped mid-reopen, perhaps
    # after every device error the service came back to running (each change of state
    # is published; the end of the sequence adds a few more round trips)
    states = [m["state"] for m in statuses_before_stop]
    changes = [s for i, s in enumerate(states) if i == 0 or s != states[i - 1]]
    recoveries = sum(
        1 for a, b in zip(changes, changes[1:], strict=False) if (a, b) == ("reconnecting", "running")
    )
    assert recoveries >= faults["disconnected"], changes
    # the real pipeline ran on the survivors (how many it gets depends on its speed on
    # this machine; what it finds is the pipeline's own tests' business)
    assert len(published) >= 10
