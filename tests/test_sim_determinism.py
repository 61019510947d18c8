"""Everything the simulator makes is a function of its config and seed: for every
registered scene profile, two cameras with the same seed, faults and moving path
deliver byte-identical streams, and another seed gives other frames.

The profiles come from ``scene_profiles()``, so a profile registered later is covered
without touching this file.
"""

from __future__ import annotations

import numpy as np
import pytest
from helpers_sim import drain

from sim_drivers.camera import SimCamera, scene_profiles

# every fault, with durations that keep the test short (no downtime, stalls shorter
# than the read timeout: the stalled frames are still lost)
FAULTS = {
    "drop": {"prob": 0.15},
    "stall": {"prob": 0.1, "duration_s": 0.02},
    "disconnect": {"at": [4], "prob": 0.05, "down_s": 0.0},
    "zero_depth": {"prob": 0.3},
    "nan_depth": {"prob": 0.3, "truncated_prob": 0.3},
    "exposure": {"prob": 0.2, "hold_frames": 2},
}
PATH = {"type": "arc", "n_views": 3, "span_deg": 30.0, "pose_noise_m": 0.002, "pose_noise_deg": 0.3}
N_READS = 6


def camera(profile: str, seed: int) -> SimCamera:
    return SimCamera(
        profile=profile, seed=seed, width=424, height=240, realtime=False, faults=FAULTS, path=PATH
    )


def stream(cam: SimCamera) -> list[tuple[int, bytes, bytes, bytes]]:
    out = drain(cam, N_READS)
    return [(f.seq, f.color.tobytes(), f.depth.tobytes(), f.T_world_camera.tobytes()) for f in out["frames"]]


@pytest.fixture(scope="module", params=sorted(scene_profiles()))
def profile(request) -> str:
    return request.param


def test_the_same_seed_faults_and_path_give_a_byte_identical_stream(profile):
    a, b = camera(profile, 21), camera(profile, 21)
    sa, sb = stream(a), stream(b)
    assert len(sa) == N_READS
    assert [s[0] for s in sa] == [s[0] for s in sb]
    for x, y in zip(sa, sb, strict=True):
        assert x == y, f"{profile}: frame {x[0]} differs"
    assert a.fault_counts == b.fault_counts and a.fault_log == b.fault_log
    assert a.frames_taken_by_faults > 0  # the faults did strike
    ta, tb = a.ground_truth(sa[-1][0]), b.ground_truth(sb[-1][0])
    assert np.array_equal(ta.instance_ids, tb.instance_ids)
    assert np.array_equal(ta.T_world_camera_reported, tb.T_world_camera_reported)


def test_another_seed_gives_other_frames(profile):
    a, c = camera(profile, 21), camera(profile, 22)
    fa, fc = a.frame_at(0), c.frame_at(0)
    assert fa.color.tobytes() != fc.color.tobytes()
    assert fa.depth.tobytes() != fc.depth.tobytes()
    assert fa.T_world_camera.tobytes() != fc.T_world_camera.tobytes()  # its own pose noise
    drain(a, N_READS), drain(c, N_READS)
    assert a.fault_log != c.fault_log  # the faults strike elsewhere
