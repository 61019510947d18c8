"""The Hokuyo SCIP 2.0 driver, run as it runs on a robot: its real pyserial client
talks to :class:`sim_drivers.scip_emulator.ScipEmulator` on a pty (and once over
pyserial's ``socket://`` URL on 127.0.0.1), created through the registry.

The protocol's arithmetic is checked against values worked out by hand from the SCIP
2.0 specification; streamed scans are checked against the simulator's own scan of
the same ``seq``. Every emulator, driver, thread and pty is closed after each test.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest
import serial

from drivers import registry
from drivers.errors import ConfigError, DeviceDisconnected, DeviceNotFound, FrameRejected, FrameTimeout
from drivers.hokuyo import (
    HokuyoLidar,
    ScanFormat,
    ScipFormatError,
    check_line,
    decode_scan,
    decode_scip,
    encode_scip,
    parse_fields,
    ranges_to_m,
    scip_checksum,
)
from sim_drivers.lidar import SimLidar
from sim_drivers.scip_emulator import ScipEmulator, default_intensity

SMALL_CORN = {"n_rows": 1, "rows_behind": 1, "row_length_m": 1.2}
N_STEPS = 1081
STEP_RAD = 2.0 * math.pi / 1440.0  # UTM-30LX: ARES 1440 steps a turn


@pytest.fixture(scope="module")
def sim() -> SimLidar:
    """One corn-row LiDAR, cast once; ``scan_at(seq)`` is a pure function of ``seq``."""
    lidar = SimLidar(profile="corn", seed=0, scene=SMALL_CORN, realtime=False)
    lidar.ground_truth(0)
    return lidar


@pytest.fixture
def emulator():
    """Factory: ``emulator(source, **kwargs)`` -> a started ScipEmulator, closed after the test."""
    made: list[ScipEmulator] = []

    def make(source=None, **kwargs) -> ScipEmulator:
        emu = ScipEmulator(source if source is not None else flat(2.0), **kwargs).start()
        made.append(emu)
        return emu

    yield make
    for emu in made:
        emu.close()
    assert not [t.name for t in threading.enumerate() if t.name.startswith("scip-emulator")]


@pytest.fixture
def lidar(emulator):
    """Factory: ``lidar(port, **config)`` -> a HokuyoLidar made by the registry (not
    opened), closed after the test and before the emulators (it depends on them)."""
    made: list[HokuyoLidar] = []

    def make(port: str, **config) -> HokuyoLidar:
        device = registry.create("lidar", {"type": "hokuyo", "port": port, "open_timeout_s": 3.0, **config})
        made.append(device)
        return device

    yield make
    for device in made:
        device.close()
    assert not [t.name for t in threading.enumerate() if t.name.startswith("hokuyo-")]


def flat(r_m: float):
    """A source whose every step reads ``r_m`` metres."""
    return lambda seq: np.full(N_STEPS, r_m)


def wait_until(predicate, timeout_s: float) -> bool:
    """Poll ``predicate()`` every 10 ms until it holds; False at the timeout."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def read_until(device: HokuyoLidar, last_seq: int, timeout_s: float = 5.0):
    """Read until a scan with ``seq >= last_seq``: ``(scans, rejections)`` (bounded)."""
    scans, rejected = [], []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            scan = device.read(0.5)
        except FrameRejected as e:
            rejected.append(e)
            continue
        scans.append(scan)
        if scan.seq >= last_seq:
            return scans, rejected
    raise AssertionError(
        f"no scan with seq >= {last_seq} within {timeout_s} s (got {[s.seq for s in scans]})"
    )


# ---------------------------------------------------------------------- protocol arithmetic


def test_scip_characters_and_sums_are_those_of_the_specification():
    # a character is 6 bits + 0x30; "1Dh" = (0x31-0x30)*64^2 + (0x44-0x30)*64 + (0x68-0x30)
    #                                     = 1*4096 + 20*64 + 56 = 5432   (the spec's example)
    assert encode_scip(5432, 3) == b"1Dh"
    assert decode_scip(b"1Dh", 3).tolist() == [5432]
    # 2 characters: "0m" = 0*64 + (0x6D-0x30) = 61
    assert decode_scip(b"0m", 2).tolist() == [61]
    # the largest 24-bit timestamp, 2^24 - 1 = 63*64^3 + 63*64^2 + 63*64 + 63 -> "oooo" (0x30+63)
    assert encode_scip(2**24 - 1, 4) == b"oooo"
    assert decode_scip(b"0000oooo", 4).tolist() == [0, 2**24 - 1]
    with pytest.raises(ValueError):
        encode_scip(2**18, 3)  # 3 characters hold 18 bits
    with pytest.raises(ValueError):
        decode_scip(b"1D~", 3)  # "~" is past "o"
    # sum = chr((sum(bytes) & 0x3F) + 0x30):
    #   "00": 0x30 + 0x30 = 96, 96 & 63 = 32, 32 + 48 = 80 = "P"   -> status line "00P"
    #   "99": 0x39 + 0x39 = 114, 114 & 63 = 50, 50 + 48 = 98 = "b" -> status line "99b"
    assert scip_checksum(b"00") == ord("P") and scip_checksum(b"99") == ord("b")
    assert check_line(b"00P") == b"00" and check_line(b"99b") == b"99"
    with pytest.raises(ScipFormatError):
        check_line(b"00Q")


def test_parameter_lines_are_summed_without_their_semicolon():
    # "DMIN:23": 68+77+73+78+58+50+51 = 455, 455 & 63 = 7, 7 + 48 = 55 = "7"
    # "DMAX:60000": 68+77+65+88+58+54+48*4 = 602, 602 & 63 = 26, 26 + 48 = 74 = "J"
    # "AMIN:0": 65+77+73+78+58+48 = 399, 399 & 63 = 15, 15 + 48 = 63 = "?"
    # (and the spec's own sample answer "VEND:Hokuyo Automatic Co.,Ltd.;[")
    lines = [b"DMIN:23;7", b"DMAX:60000;J", b"AMIN:0;?", b"VEND:Hokuyo Automatic Co.,Ltd.;["]
    assert parse_fields(lines) == {
        "DMIN": "23",
        "DMAX": "60000",
        "AMIN": "0",
        "VEND": "Hokuyo Automatic Co.,Ltd.",
    }
    with pytest.raises(ScipFormatError):
        parse_fields([b"DMIN:23;8"])


def test_a_hand_built_md_scan_decodes_to_its_values():
    fmt = ScanFormat(start_step=0, end_step=2)
    assert fmt.command() == b"MD0000000201000"
    # values 5432, 23 and 1 -> "1Dh" "00G" "001" ("G" = 0x47 - 0x30 = 23);
    # line sum: 49+68+104+48+48+71+48+48+49 = 533, 533 & 63 = 21, 21 + 48 = 69 = "E"
    # timestamp 64 ms -> "0010", sum 48*3 + 49 = 193, 193 & 63 = 1 -> "1"
    lines = [b"MD0000000201000", b"99b", b"00101", b"1Dh00G001E"]
    stamp_ms, ranges_mm, intensities = decode_scan(lines, fmt)
    assert stamp_ms == 64 and ranges_mm.tolist() == [5432, 23, 1] and intensities is None
    # DMIN 23 mm: 1 is an error code -> NaN; 23 mm is the shortest valid reading
    m = ranges_to_m(ranges_mm, 23, 60000)
    assert m.dtype == np.float32 and m[0] == np.float32(5.432) and m[1] == np.float32(0.023)
    assert np.isnan(m[2])
    with pytest.raises(ScipFormatError, match="data line 0"):
        decode_scan([*lines[:3], b"1Dh00G001F"], fmt)
    with pytest.raises(ScipFormatError, match="data characters"):
        # a well-summed line of two values (49+68+104+48+48+71 = 388, & 63 = 4 -> "4"): one short
        decode_scan([*lines[:3], b"1Dh00G4"], fmt)
    with pytest.raises(ScipFormatError, match="status"):
        decode_scan([lines[0], b"00P", *lines[2:]], fmt)


def test_the_emulator_answers_raw_scip_commands_and_respects_the_scan_count(emulator):
    emu = emulator(flat(1.0))
    with serial.Serial(emu.slave_path, timeout=3.0) as port:
        port.write(b"ZZ\n")
        # an unknown command: echo, status "0E" ("0"+"E" = 48+69 = 117, & 63 = 53, + 48 = "e")
        assert port.read_until(b"\n\n") == b"ZZ\n0Ee\n\n"
        port.write(b"MD0540054201002\n")  # steps 540..542, 2 scans
        assert port.read_until(b"\n\n") == b"MD0540054201002\n00P\n\n"
        echoes = []
        for _ in range(2):
            lines = port.read_until(b"\n\n").split(b"\n")
            echoes.append(lines[0])
            # 1.000 m = 1000 mm = 0*4096 + 15*64 + 40 -> "0?X" three times
            assert lines[1] == b"99b" and lines[3] == b"0?X0?X0?X" + bytes([scip_checksum(b"0?X" * 3)])
        assert echoes == [b"MD0540054201001", b"MD0540054201000"]  # the count goes down
        assert emu.wait_for(lambda: not emu.streaming, 3.0)
    assert emu.sent_seqs == [0, 1]


# ---------------------------------------------------------------------- the driver on a pty


def test_open_reads_vv_and_pp_into_info_and_scans_amin_to_amax(emulator, lidar):
    version = {"VEND": "Hokuyo Automatic Co.,Ltd.", "PROD": "SOKUIKI Sensor UST-10LX", "SERI": "H1234567"}
    emu = emulator(flat(1.5), params={"MODL": "UST-10LX", "DMIN": 20, "DMAX": 30000}, version=version)
    device = lidar(emu.slave_path)
    assert emu.commands == []  # constructing it touched nothing
    device.open()
    info = device.info()
    assert info["type"] == "hokuyo" and info["model"] == "UST-10LX" and info["serial"] == "H1234567"
    assert info["vendor"] == "Hokuyo Automatic Co.,Ltd." and info["product"] == "SOKUIKI Sensor UST-10LX"
    assert info["firmware"] == "1.1.0(emulated)" and info["protocol"] == "SCIP 2.0"
    assert (info["dmin_mm"], info["dmax_mm"], info["ares"]) == (20, 30000, 1440)
    assert (info["amin"], info["amax"], info["afrt"], info["scan_rpm"]) == (0, 1080, 540, 2400)
    assert (info["start_step"], info["end_step"], info["n_beams"]) == (0, 1080, N_STEPS)
    assert info["scan_period_s"] == pytest.approx(0.025)  # 60 s / 2400 rpm
    assert emu.commands == ["QT", "SCIP2.0", "VV", "PP", "II", "BM", "MD0000108001000"]
    scan = device.read(3.0)
    assert len(scan.ranges_m) == N_STEPS and np.all(scan.ranges_m == np.float32(1.5))
    assert scan.intensities.size == 0 and scan.frame_id == "laser"
    counters = device.info()
    assert counters["scans"] >= 1 and counters["scans_rejected"] == 0


def test_a_streamed_scan_equals_the_simulators_scan_of_the_same_seq(sim, emulator, lidar):
    emu = emulator(sim)
    device = lidar(emu.slave_path, frame_id="utm30")
    device.open()
    scans, rejected = read_until(device, 5)
    assert not rejected and len(scans) >= 2
    seqs = [s.seq for s in scans]
    assert seqs == sorted(set(seqs))  # never the same scan twice
    for scan in scans:
        want = sim.scan_at(scan.seq)
        assert scan.angle_min == want.angle_min and scan.angle_increment == want.angle_increment
        np.testing.assert_array_equal(scan.angles, want.angles)
        assert scan.angles[540] == 0.0 and scan.angles[0] == -540 * STEP_RAD
        np.testing.assert_array_equal(np.isnan(scan.ranges_m), np.isnan(want.ranges_m))
        ok = np.isfinite(want.ranges_m)
        assert ok.sum() > 100  # the corn row is in view
        np.testing.assert_array_equal(np.rint(scan.ranges_m[ok] * 1000), np.rint(want.ranges_m[ok] * 1000))
        np.testing.assert_array_equal(scan.ranges_m[ok], want.ranges_m[ok])  # bit-exact, even
        assert scan.stamp_ns == scan.seq * 25_000_000  # the emulator's clock starts at 0
        assert scan.frame_id == "utm30" and abs(scan.host_stamp_ns - time.time_ns()) < 5e9
    assert emu.sent_seqs[: scans[-1].seq + 1] == list(range(scans[-1].seq + 1))


def test_a_step_window_with_clusters_has_the_angles_of_its_first_steps(sim, emulator, lidar):
    emu = emulator(sim)
    device = lidar(emu.slave_path, start_step=100, end_step=200, cluster=3)
    device.open()
    assert emu.commands[-1] == "MD0100020003000"
    scan = device.read(3.0)
    # 101 steps in groups of 3: 34 values (33 * 3 = 99), the last group steps 199 and 200
    assert len(scan.ranges_m) == 34 and device.info()["n_beams"] == 34
    assert scan.angle_min == (100 - 540) * STEP_RAD and scan.angle_increment == 3 * STEP_RAD
    truth = np.concatenate([sim.scan_at(scan.seq).ranges_m[100:201], [np.nan]]).reshape(34, 3)
    # the emulator sends each group's shortest return (NaN when the group has none)
    want = np.min(np.where(np.isnan(truth), np.inf, truth), axis=1)
    want[np.isinf(want)] = np.nan
    assert np.isfinite(want).sum() > 5
    np.testing.assert_array_equal(scan.ranges_m, want)


def test_ranges_under_dmin_or_over_dmax_read_nan(emulator, lidar):
    ranges = np.full(N_STEPS, 5.0)
    # 0.010 m -> 10 mm < DMIN 23; NaN -> error code 1; 23 mm and 60 m are the limits themselves
    ranges[:6] = [0.010, np.nan, 0.023, 60.0, 60.001, 100.0]
    emu = emulator(lambda seq: ranges, params={"DMIN": 23, "DMAX": 60000})
    device = lidar(emu.slave_path)
    device.open()
    got = device.read(3.0).ranges_m
    assert np.isnan(got[0]) and np.isnan(got[1]) and np.isnan(got[4]) and np.isnan(got[5])
    assert got[2] == np.float32(0.023) and got[3] == np.float32(60.0)
    assert np.all(got[6:] == np.float32(5.0))


def test_me_streams_ranges_and_intensities(sim, emulator, lidar):
    def intensities(seq: int) -> np.ndarray:
        return (np.arange(N_STEPS) * 7 + seq) % 4096

    emu = emulator(sim, intensities=intensities)
    device = lidar(emu.slave_path, intensities=True)
    device.open()
    assert emu.commands[-1] == "ME0000108001000" and device.info()["intensities"] is True
    scans, _ = read_until(device, 2)
    for scan in scans:
        assert scan.intensities.dtype == np.float32 and scan.intensities.shape == (N_STEPS,)
        np.testing.assert_array_equal(scan.intensities, intensities(scan.seq).astype(np.float32))
        want = sim.scan_at(scan.seq).ranges_m
        np.testing.assert_array_equal(np.isnan(scan.ranges_m), np.isnan(want))
        np.testing.assert_array_equal(scan.ranges_m[np.isfinite(want)], want[np.isfinite(want)])


def test_me_without_an_intensity_source_sends_the_default_model(emulator, lidar):
    ranges = np.linspace(0.5, 20.0, N_STEPS)
    ranges[::10] = np.nan
    emu = emulator(lambda seq: ranges)
    device = lidar(emu.slave_path, intensities=True)
    device.open()
    scan = device.read(3.0)
    # 6000 / (1 + r), rounded; 0 where there is no return
    np.testing.assert_array_equal(scan.intensities, default_intensity(ranges).astype(np.float32))
    assert scan.intensities[0] == 0 and scan.intensities[1] == round(6000 / (1 + ranges[1]))


def test_the_24_bit_device_clock_wraps_into_a_growing_stamp(emulator, lidar):
    start_ms = 2**24 - 60  # the counter goes round between scan 2 (2^24 - 10) and scan 3 (15)
    emu = emulator(flat(3.0), timestamp_start_ms=start_ms)
    assert emu.scan_stamp_ms(2) == 2**24 - 10 and emu.scan_stamp_ms(3) == 15
    device = lidar(emu.slave_path)
    device.open()
    scans, _ = read_until(device, 6)
    assert scans[-1].seq >= 6
    for scan in scans:
        assert scan.stamp_ns == (start_ms + 25 * scan.seq) * 1_000_000
    assert np.all(np.diff([s.stamp_ns for s in scans]) > 0)


HANDSHAKE = ["QT", "SCIP2.0", "VV", "PP", "II", "BM", "MD0000108001000"]


@pytest.mark.parametrize("old_start_ms", [2**23 + 1000, 100_000], ids=["old-past-half", "old-before-half"])
def test_a_power_cycled_device_restarts_its_clock_without_a_false_wrap(emulator, lidar, old_start_ms):
    # Session 1 ends with the counter at old_start_ms + 25 ms * seq; the device is then
    # switched off and on and its counter restarts at 5 ms. Unwrapped as one clock across
    # the reopen, 5 ms after 2**23 + 1000 ms is a step back by over half the counter: a
    # false wrap to 2**24 + 5 ms, 2.3 h after the last scan; after 100 000 ms it is a
    # stamp 100 s in the past.
    emu = emulator(flat(3.0), timestamp_start_ms=old_start_ms)
    device = lidar(emu.slave_path)
    device.open()
    first, _ = read_until(device, 3)
    for scan in first:  # the first session's stamps are the device's own clock
        assert scan.stamp_ns == (old_start_ms + 25 * scan.seq) * 1_000_000
    last = first[-1]
    device.close()
    emu.power_cycle(timestamp_start_ms=5)
    device.open()
    assert emu.commands[-7:] == HANDSHAKE
    second, _ = read_until(device, last.seq + 4)
    seqs, stamps = [s.seq for s in second], [s.stamp_ns for s in second]
    assert len(second) >= 2 and seqs[0] > last.seq and np.all(np.diff(seqs) > 0)  # seq goes on
    assert stamps[0] > last.stamp_ns and np.all(np.diff(stamps) > 0)
    # within the new session the stamps are the device's clock again, 25 ms a scan,
    # and seq follows that clock
    for a, b in zip(second[:-1], second[1:], strict=True):
        assert b.stamp_ns - a.stamp_ns == 25_000_000 * (b.seq - a.seq)
    # across the reopen the stamp moved on by the host's gap (not 4.66 h, not backwards)
    step_ns = second[0].stamp_ns - last.stamp_ns
    host_ns = second[0].host_stamp_ns - last.host_stamp_ns
    assert abs(step_ns - host_ns) < 3e9, (step_ns, host_ns)


def test_a_corrupt_last_scan_is_raised_as_frame_rejected_and_counted(emulator, lidar):
    # scan 3 is the last one sent and its first data line has a wrong sum: whatever the
    # timing, the newest thing the driver has is that rejection
    emu = emulator(flat(2.5), corrupt_scans={3}, max_scans=4)
    # the device goes silent after scan 3 on purpose: no disconnect watchdog, reads time out
    device = lidar(emu.slave_path, disconnect_after_s=None)
    device.open()
    assert emu.wait_for(lambda: not emu.running, 3.0)
    assert wait_until(lambda: device.info()["scans_rejected"] == 1, 3.0)  # the driver has it all
    with pytest.raises(FrameRejected, match=r"scan after seq 2 rejected: data line 0: bad sum"):
        device.read(3.0)
    with pytest.raises(FrameTimeout):
        device.read(0.1)  # taken: it is not raised twice, and no stale scan comes back
    info = device.info()
    # scans 0, 1 and 2 were decoded and each replaced unread by the next thing to come
    assert (info["scans"], info["scans_dropped"], info["scans_rejected"]) == (3, 3, 1)


def test_after_a_corrupt_scan_the_next_one_is_fine(sim, emulator, lidar):
    emu = emulator(sim, corrupt_scans={3})
    device = lidar(emu.slave_path)
    device.open()
    scans, rejected = read_until(device, 6)
    assert 3 not in [s.seq for s in scans]
    assert len(rejected) <= 1 and device.info()["scans_rejected"] == 1
    after = [s for s in scans if s.seq > 3]
    assert after and 3 in emu.sent_seqs
    for scan in after:  # the simulator's noise differs every seq: this checks the numbering too
        np.testing.assert_array_equal(
            np.nan_to_num(scan.ranges_m), np.nan_to_num(sim.scan_at(scan.seq).ranges_m)
        )


def test_a_stalled_device_times_out_and_resumes(emulator, lidar):
    emu = emulator(flat(4.0), stall_after=2)
    # a stall shorter than disconnect_after_s is only timeouts (30 s: well past this test)
    device = lidar(emu.slave_path, disconnect_after_s=30.0)
    device.open()
    read_until(device, 2)
    t0 = time.monotonic()
    with pytest.raises(FrameTimeout, match="no scan within 0.2 s"):
        device.read(0.2)
    assert 0.15 < time.monotonic() - t0 < 3.0
    emu.resume()
    scan = device.read(3.0)
    # the device made no scans while stalled: the numbering goes on from 3, none lost
    assert scan.seq >= 3 and emu.sent_seqs[: scan.seq + 1] == list(range(scan.seq + 1))
    assert scan.stamp_ns == scan.seq * 25_000_000


def test_a_dead_socket_link_is_a_disconnect_and_a_reopen_re_handshakes(emulator, lidar):
    # over socket:// a peer that stops sending (gone without a FIN, or hung) raises no
    # read error: only disconnect_after_s of silence from a streaming device tells
    emu = emulator(flat(2.0), tcp=True)
    device = lidar(emu.url, disconnect_after_s=0.3)
    device.open()
    before = device.read(3.0)
    emu.stall()
    t0 = time.monotonic()
    last_host_ns = before.host_stamp_ns  # when the newest scan's last byte came
    with pytest.raises(DeviceDisconnected, match=r"sent nothing for \d+\.\d s while streaming"):
        while time.monotonic() - t0 < 3.0:  # bounded: without the watchdog, timeouts only
            try:
                last_host_ns = device.read(0.1).host_stamp_ns  # one sent as it stalled may come
            except FrameTimeout:
                pass
    # the silence is counted from the last byte, which came with the newest scan
    assert time.time_ns() - last_host_ns >= 0.3e9
    with pytest.raises(DeviceDisconnected):
        device.read(0.1)  # and it stays, until the service closes and reopens it
    emu.resume()
    device.close()
    n_commands = len(emu.commands)
    device.open()  # a fresh connection and the whole handshake again
    assert emu.commands[n_commands:] == HANDSHAKE
    scan = device.read(3.0)
    assert scan.seq > before.seq and np.all(scan.ranges_m == np.float32(2.0))


def test_the_emulator_vanishing_raises_device_disconnected(emulator, lidar):
    emu = emulator(flat(2.0))
    device = lidar(emu.slave_path)
    device.open()
    device.read(3.0)
    emu.vanish()
    with pytest.raises(DeviceDisconnected, match="went away"):
        for _ in range(10):  # a scan already decoded may come first; the disconnect follows
            device.read(3.0)
    with pytest.raises(DeviceDisconnected):
        device.read(0.1)  # and stays
    device.close()  # no QT to a port that is gone, and no error
    with pytest.raises(DeviceNotFound, match="lidar.port"):
        device.open()  # the pty is gone with it


def test_vanish_after_a_scan_ends_the_stream_with_a_disconnect(emulator, lidar):
    emu = emulator(flat(2.0), vanish_after=1)
    device = lidar(emu.slave_path)
    device.open()
    seen = []
    with pytest.raises(DeviceDisconnected):
        for _ in range(10):
            seen.append(device.read(3.0).seq)
    assert set(seen) <= {0, 1}


def test_a_missing_port_is_device_not_found_naming_lidar_port(lidar):
    device = lidar("/dev/ttyACM_harvestd_missing")
    with pytest.raises(DeviceNotFound) as e:
        device.open()
    msg = str(e.value)
    assert msg.startswith("lidar.port:") and "/dev/ttyACM_harvestd_missing" in msg
    assert "serial ports found" in msg  # "serial ports found: ..." or "no serial ports found"
    assert not device.is_open


def test_a_silent_device_is_not_a_scip_device(emulator, lidar):
    emu = emulator(flat(2.0), silent=True)
    device = lidar(emu.slave_path, open_timeout_s=0.3)
    t0 = time.monotonic()
    with pytest.raises(DeviceNotFound, match=r"lidar.port: .* is not a SCIP 2.0 device \(no answer to QT"):
        device.open()
    assert 0.25 < time.monotonic() - t0 < 3.0 and not device.is_open
    assert emu.commands == ["QT"]


def test_close_sends_qt_and_the_stream_stops(emulator, lidar):
    emu = emulator(flat(2.0))
    device = lidar(emu.slave_path)
    device.open()
    device.read(3.0)
    assert emu.streaming
    device.close()
    assert emu.commands[-1] == "QT" and not emu.streaming and not emu.laser_on
    sent = len(emu.sent_seqs)
    time.sleep(0.1)  # four scan periods
    assert len(emu.sent_seqs) == sent
    assert not [t for t in threading.enumerate() if t.name.startswith("hokuyo-")]
    device.open()  # and it opens again on the same port, seq going on
    assert device.read(3.0).seq > 0


def test_config_errors_name_the_field(emulator, lidar):
    with pytest.raises(ConfigError, match=r"^lidar\.port: missing"):
        registry.create("lidar", {"type": "hokuyo"})
    bad = [
        ("cluster", 0),
        ("baudrate", "fast"),
        ("intensities", "yes"),
        ("open_timeout_s", 0),
        ("disconnect_after_s", 0),
        ("disconnect_after_s", "2 s"),
    ]
    for key, value in bad:
        with pytest.raises(ConfigError, match=rf"^lidar\.{key}:"):
            registry.create("lidar", {"type": "hokuyo", "port": "/dev/ttyACM0", key: value})
    emu = emulator(flat(2.0))
    device = lidar(emu.slave_path, end_step=1081)  # AMAX is 1080: known only once PP is read
    with pytest.raises(ConfigError, match=r"^lidar\.end_step: must be in 0\.\.1080"):
        device.open()
    assert not device.is_open and "MD0000108101000" not in emu.commands


def test_the_same_client_runs_over_a_socket_url(sim, emulator, lidar):
    emu = emulator(sim, tcp=True)
    assert emu.url.startswith("socket://127.0.0.1:")
    device = lidar(emu.url)
    device.open()
    scans, rejected = read_until(device, 3)
    assert not rejected
    for scan in scans:
        want = sim.scan_at(scan.seq).ranges_m
        np.testing.assert_array_equal(np.isnan(scan.ranges_m), np.isnan(want))
        np.testing.assert_array_equal(scan.ranges_m[np.isfinite(want)], want[np.isfinite(want)])
    device.close()
    assert emu.wait_for(lambda: emu.commands[-1:] == ["QT"] and not emu.streaming, 3.0)


def test_a_reader_thread_that_fails_unexpectedly_is_a_disconnect_not_endless_timeouts(
    emulator, lidar, caplog
):
    emu = emulator(flat(2.0))
    dev = lidar(emu.slave_path, disconnect_after_s=None)
    dev.open()
    dev.read(3.0)

    def broken(*args, **kwargs):
        raise RuntimeError("a bug in the decoder")

    dev._on_message = broken  # the next scan message the reader hands on fails
    with pytest.raises(DeviceDisconnected, match="reader .* failed: RuntimeError: a bug in the decoder"):
        for _ in range(40):  # a scan every 25 ms: the failure comes within a few reads
            dev.read(3.0)
    assert "the reader thread failed" in caplog.text
    with pytest.raises(DeviceDisconnected):
        dev.read(0.1)  # it stays failed until reopened
