"""Seeded random streams of the simulator: one independent generator per
``(seed, frame seq, stream)``.

A frame's noise, its pose jitter, the pose noise an arm reports and the faults that
hit it each draw from their own stream, so that switching one of them on or off never
changes the others, and a frame is the same whatever order frames are read in.
"""

from __future__ import annotations

import numpy as np

#: stream ids (never renumber: that would change every simulated frame)
STREAM_SENSOR = 0  # sensor noise of the frame (sensors.py)
STREAM_PATH = 1  # true pose jitter of the camera (paths.py)
STREAM_POSE_NOISE = 2  # error of the pose the arm reports (paths.py)
STREAM_FAULT_DECISION = 3  # which faults hit the frame (faults.py)
STREAM_FAULT_CONTENT = 4  # where and how much (faults.py)


def frame_rng(seed: int, seq: int, stream: int) -> np.random.Generator:
    """The generator of one frame's random ``stream``: PCG64 seeded from
    ``(seed, seq, stream)``, so a frame's noise does not depend on when it is read."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, seq, stream])))
