"""``HokuyoLidar``: a Hokuyo UTM-30LX-class 2D LiDAR over SCIP 2.0 (config ``lidar: {type: hokuyo}``).

The device is a serial port (USB-ACM, ``/dev/ttyACM0``) or, for the Ethernet models,
a pyserial URL such as ``socket://192.168.0.10:10940``; pyserial is imported lazily in
:meth:`HokuyoLidar.open`. SCIP 2.0 in brief: a command is ASCII ending in LF; the
device echoes it, sends a status line (two characters and a sum) and data lines,
and ends the reply with an empty line. Numbers are sent as 6-bit characters offset
by 0x30, most significant first; every data line ends with its sum character
``chr((sum(bytes) & 0x3F) + 0x30)`` and a scan's range data is cut into lines of 64
characters, each with its own sum. Ranges are millimetres (3 characters, up to
262143); a value under the device's ``DMIN`` is an error code (no echo, too bright,
...) and reads NaN here, as does one above ``DMAX``. Step ``s`` points at
``(s - AFRT) * 2 pi / ARES`` radians, counter-clockwise from the laser frame's x axis
(x forward, y left, z up): step ``AFRT`` is straight ahead. The device's timestamp
is a 24-bit millisecond counter that wraps every 4.66 h; the driver unwraps it into
``stamp_ns`` within one open session. A reopen starts the unwrapping afresh (a
power-cycled device restarts its counter) and shifts the new session's stamps so its
first scan comes after the old session's last by the host's measured gap: stamps on
either side of a reopen are not on one clock. ``seq`` is the device's scan count as
its clock tells it (the timestamp step divided by the scan period), so a gap means
scans that were lost or rejected on the way. A streaming device that sends nothing
for ``disconnect_after_s`` is taken for gone (``DeviceDisconnected``), as a dead TCP
link or an unplugged RS-232 line never raises an error of its own.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers.errors import (
    ConfigError,
    DeviceDisconnected,
    DeviceNotFound,
    DriverError,
    FrameRejected,
    FrameTimeout,
)
from drivers.interfaces import Lidar2D
from drivers.types import LaserScan

log = logging.getLogger(__name__)

#: SCIP characters carry 6 bits each, sent as that value + 0x30 ("0" .. "o")
CHAR_OFFSET = 0x30
#: range data is cut into lines of this many characters, each with its own sum
BLOCK_CHARS = 64
#: the timestamp is a 24-bit millisecond counter
STAMP_MODULUS_MS = 1 << 24
#: status of a scan in a MD/ME stream ("00" is the command's acknowledgement)
STATUS_SCAN = b"99"
#: characters per value: 3 for a range (MD/ME), 3 more for an ME intensity
RANGE_CHARS = 3

# How long one read of the port blocks in the reader thread: bounds how long close()
# waits for it to notice the stop flag.
_POLL_S = 0.05
# A reply that grows past this without its empty-line end is garbage (wrong baud rate,
# another protocol): dropped and counted as a rejected scan.
_MAX_MESSAGE_BYTES = 1 << 20
# close() waits this long for the QT acknowledgement before closing the port anyway.
_QT_TIMEOUT_S = 0.3


def scip_checksum(data: bytes) -> int:
    """The SCIP 2.0 sum character of ``data``, as a byte value: the low 6 bits of the
    sum of its bytes, plus 0x30 (``b"00"`` -> ``ord("P")``)."""
    return (sum(data) & 0x3F) + CHAR_OFFSET


def encode_scip(value: int, n_chars: int) -> bytes:
    """``value`` (0 .. 64**n_chars - 1) as ``n_chars`` SCIP characters, most significant first."""
    if not 0 <= value < 1 << (6 * n_chars):
        raise ValueError(f"{value} does not fit in {n_chars} SCIP characters")
    return bytes(((value >> (6 * (n_chars - 1 - i))) & 0x3F) + CHAR_OFFSET for i in range(n_chars))


def decode_scip(chars: bytes, n_chars: int) -> np.ndarray:
    """``(len(chars) // n_chars,)`` int64: consecutive ``n_chars``-character SCIP values.

    Raises ``ValueError`` when the length is not a multiple of ``n_chars`` or a
    character is outside ``"0"`` .. ``"o"``.
    """
    raw = np.frombuffer(chars, dtype=np.uint8).astype(np.int64) - CHAR_OFFSET
    if len(raw) % n_chars:
        raise ValueError(f"{len(raw)} characters are not a whole number of {n_chars}-character values")
    if raw.size and (raw.min() < 0 or raw.max() > 0x3F):
        raise ValueError("a character outside the SCIP range '0'..'o'")
    weights = 1 << (6 * np.arange(n_chars - 1, -1, -1, dtype=np.int64))
    return raw.reshape(-1, n_chars) @ weights


class ScipFormatError(ValueError):
    """A reply that breaks SCIP 2.0's framing or sums; ``str()`` says where."""


def check_line(line: bytes) -> bytes:
    """The data of one SCIP line whose last byte is the sum of the others; raises
    :class:`ScipFormatError` when the sum does not match."""
    if len(line) < 2:
        raise ScipFormatError(f"line {line!r} is too short to carry a sum")
    data, got = line[:-1], line[-1]
    want = scip_checksum(data)
    if got != want:
        raise ScipFormatError(f"bad sum in {line[:20]!r}: {chr(got)!r}, expected {chr(want)!r}")
    return data


def parse_status(line: bytes) -> bytes:
    """The two status characters of a status line (``b"00P"`` -> ``b"00"``); a SCIP 1.1
    device answers a bare status without a sum, which is accepted as it is."""
    if len(line) == 3:
        return check_line(line)
    if 1 <= len(line) <= 2:
        return line
    raise ScipFormatError(f"malformed status line {line!r}")


def parse_fields(lines: list[bytes]) -> dict[str, str]:
    """The ``KEY:value;sum`` lines of a VV, PP or II reply as ``{KEY: value}``.

    The sum covers ``KEY:value`` (not the ``;``): ``b"DMIN:23;7"`` -> ``{"DMIN": "23"}``.
    """
    fields: dict[str, str] = {}
    for line in lines:
        cut = line.rfind(b";")
        if cut < 0 or cut != len(line) - 2 or b":" not in line[:cut]:
            raise ScipFormatError(f"malformed parameter line {line!r}")
        want = scip_checksum(line[:cut])
        if line[-1] != want:
            raise ScipFormatError(f"bad sum in {line!r}: {chr(line[-1])!r}, expected {chr(want)!r}")
        key, _, value = line[:cut].decode("ascii", "replace").partition(":")
        fields[key] = value
    return fields


@dataclass(frozen=True)
class ScanFormat:
    """What a MD/ME stream sends: steps ``start_step`` .. ``end_step`` in groups of
    ``cluster`` (one value a group), ranges only (MD) or range-intensity pairs (ME)."""

    start_step: int
    end_step: int
    cluster: int = 1
    intensities: bool = False

    @property
    def n_values(self) -> int:
        """Values a scan: the last group may be short."""
        return -(-(self.end_step - self.start_step + 1) // self.cluster)

    @property
    def data_chars(self) -> int:
        return self.n_values * RANGE_CHARS * (2 if self.intensities else 1)

    def command(self, n_scans: int = 0) -> bytes:
        """The MD/ME command line without its LF (``n_scans`` 0: until QT, at most 99;
        interval 0)."""
        if not 0 <= n_scans <= 99:
            raise ValueError(f"SCIP scan count is two digits (0: until QT), got {n_scans}")
        name = "ME" if self.intensities else "MD"
        return f"{name}{self.start_step:04d}{self.end_step:04d}{self.cluster:02d}0{n_scans:02d}".encode()

    def message_bytes(self) -> int:
        """Length of one scan message: echo, status, timestamp, data lines, empty line."""
        n = self.data_chars
        return len(self.command()) + 1 + 4 + 6 + n + 2 * -(-n // BLOCK_CHARS) + 1


def decode_scan(lines: list[bytes], fmt: ScanFormat) -> tuple[int, np.ndarray, np.ndarray | None]:
    """Decode the lines of one MD/ME scan message (echo, status, timestamp, data).

    Returns ``(stamp_ms, ranges_mm, intensities)``: the raw 24-bit timestamp,
    ``(n_values,)`` int64 raw range values (error codes included) and, for ME,
    ``(n_values,)`` int64 intensities (else None). Raises :class:`ScipFormatError`
    for a wrong echo, status, length or sum.
    """
    if len(lines) < 4:
        raise ScipFormatError(f"scan message of {len(lines)} lines (at least 4 expected)")
    echo, status = lines[0], parse_status(lines[1])
    if echo[:13] != fmt.command()[:13]:
        raise ScipFormatError(f"echo {echo[:20]!r} is not of the stream {fmt.command()[:13]!r}")
    if status != STATUS_SCAN:
        raise ScipFormatError(f"status {status.decode('ascii', 'replace')!r} (not a scan)")
    stamp = check_line(lines[2])
    if len(stamp) != 4:
        raise ScipFormatError(f"timestamp of {len(stamp)} characters (4 expected)")
    blocks = lines[3:]
    for i, block in enumerate(blocks):
        size = len(block) - 1
        if size > BLOCK_CHARS or (size != BLOCK_CHARS and i != len(blocks) - 1) or size < 1:
            raise ScipFormatError(f"data line {i} of {size} characters")
        try:
            check_line(block)
        except ScipFormatError as e:
            raise ScipFormatError(f"data line {i}: {e}") from None
    data = b"".join(block[:-1] for block in blocks)
    if len(data) != fmt.data_chars:
        raise ScipFormatError(f"{len(data)} data characters, expected {fmt.data_chars}")
    try:
        stamp_ms = int(decode_scip(stamp, 4)[0])
        values = decode_scip(data, RANGE_CHARS)
    except ValueError as e:
        raise ScipFormatError(str(e)) from None
    if fmt.intensities:
        return stamp_ms, values[0::2], values[1::2]
    return stamp_ms, values, None


def ranges_to_m(ranges_mm: np.ndarray, dmin_mm: int, dmax_mm: int) -> np.ndarray:
    """``(N,)`` float32 metres from raw range values: NaN below ``dmin_mm`` (the error
    codes) and above ``dmax_mm``."""
    ok = (ranges_mm >= dmin_mm) & (ranges_mm <= dmax_mm)
    # mm / 1000 in float64 first: the nearest double to the millimetre value, then float32
    return np.where(ok, ranges_mm / 1000.0, np.nan).astype(np.float32)


def _import_serial():
    try:
        import serial
        import serial.tools.list_ports
    except ImportError as e:
        raise ImportError("drivers.hokuyo needs pyserial: pip install 'harvestd[lidar]'") from e
    return serial


def _check_int(field: str, value: Any, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise ConfigError(field, f"expected an integer in {lo}..{hi}, got {value!r}")
    return value


class _NoReply(Exception):
    """The device did not answer a command within the time given."""


class HokuyoLidar(Lidar2D):
    """A SCIP 2.0 LiDAR streaming MD (ranges) or ME (ranges and intensities) scans.

    Config (``ConfigError("lidar.<key>", ...)`` for a bad value):
        port: the serial device (``/dev/ttyACM0``) or pyserial URL
            (``socket://192.168.0.10:10940``); required.
        baudrate: of a real serial line (USB-ACM ignores it), default 115200.
        intensities: False: MD, ranges only; True: ME, ranges and intensities.
        start_step, end_step: the steps scanned (default the device's AMIN and AMAX).
        cluster: adjacent steps merged into one value, 1..99 (default 1).
        frame_id: the laser frame's name (default ``"laser"``).
        open_timeout_s: how long each handshake command may take to be answered.
        disconnect_after_s: seconds without a byte from the streaming device after
            which reads raise ``DeviceDisconnected`` (default 2.0, 80 UTM-30LX scan
            periods; None: never, every read just times out).

    A scan that arrives corrupt (a bad sum, a wrong length, an unexpected status) is
    counted (``scans_rejected``) and raised as ``FrameRejected`` by the read that would
    have returned it, unless a good scan arrived after it before that read: reads
    return the newest scan, and a scan overwritten unread is counted ``scans_dropped``.
    """

    type_name = "hokuyo"

    def __init__(
        self,
        name: str = "lidar",
        port: str | None = None,
        baudrate: int = 115200,
        intensities: bool = False,
        start_step: int | None = None,
        end_step: int | None = None,
        cluster: int = 1,
        frame_id: str = "laser",
        open_timeout_s: float = 2.0,
        disconnect_after_s: float | None = 2.0,
    ) -> None:
        super().__init__(name=name)
        if port is None or port == "":
            raise ConfigError(
                "lidar.port",
                "missing: the LiDAR's serial port or URL, e.g. /dev/ttyACM0 or socket://HOST:10940",
            )
        if not isinstance(port, str):
            raise ConfigError("lidar.port", f"expected a device path or URL, got {port!r}")
        self.port = port
        self.baudrate = _check_int("lidar.baudrate", baudrate, 1, 10_000_000)
        if not isinstance(intensities, bool):
            raise ConfigError("lidar.intensities", f"expected true or false, got {intensities!r}")
        self.intensities = intensities
        self.start_step = None if start_step is None else _check_int("lidar.start_step", start_step, 0, 9999)
        self.end_step = None if end_step is None else _check_int("lidar.end_step", end_step, 0, 9999)
        if self.start_step is not None and self.end_step is not None and self.end_step < self.start_step:
            raise ConfigError(
                "lidar.end_step", f"must be >= start_step {self.start_step}, got {self.end_step}"
            )
        self.cluster = _check_int("lidar.cluster", cluster, 1, 99)
        if not isinstance(frame_id, str) or not frame_id:
            raise ConfigError("lidar.frame_id", f"expected a non-empty string, got {frame_id!r}")
        self.frame_id = frame_id
        ok = isinstance(open_timeout_s, (int, float)) and not isinstance(open_timeout_s, bool)
        if not ok or not math.isfinite(open_timeout_s) or not 0 < open_timeout_s <= 60:
            raise ConfigError("lidar.open_timeout_s", f"expected seconds in (0, 60], got {open_timeout_s!r}")
        self.open_timeout_s = float(open_timeout_s)
        if disconnect_after_s is not None:
            ok = isinstance(disconnect_after_s, (int, float)) and not isinstance(disconnect_after_s, bool)
            if not ok or not math.isfinite(disconnect_after_s) or not 0 < disconnect_after_s <= 3600:
                raise ConfigError(
                    "lidar.disconnect_after_s",
                    f"expected seconds in (0, 3600] or null (never), got {disconnect_after_s!r}",
                )
            disconnect_after_s = float(disconnect_after_s)
        self.disconnect_after_s = disconnect_after_s

        self._serial = None
        self._buf = bytearray()
        self._fmt: ScanFormat | None = None
        self._version: dict[str, str] = {}
        self._params: dict[str, str] = {}
        self._status: dict[str, str] = {}
        self._dmin = self._dmax = 0
        self._period_ms = 25.0
        self._angle_min = self._angle_increment = 0.0
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._cond = threading.Condition()
        self._pending: LaserScan | FrameRejected | None = None
        self._failure: str | None = None
        # the device clock of this session: the 24-bit counter unwrapped, plus an offset
        # that puts the session after the previous one (see _session_stamp_ms)
        self._last_raw_ms: int | None = None
        self._wraps = 0
        self._offset_ms = 0
        self._last_stamp_ms: int | None = None
        # (stamp_ms, monotonic s) of the last scan of the last session that had one
        self._prev_end: tuple[int, float] | None = None
        self._last_seq = -1
        self._last_scan_mono: float | None = None
        self.counters = {"scans": 0, "scans_rejected": 0, "scans_dropped": 0}
        self._last_reject: str | None = None

    # ------------------------------------------------------------------ open / close

    def _do_open(self) -> None:
        serial = _import_serial()
        try:
            ser = serial.serial_for_url(self.port, baudrate=self.baudrate, timeout=_POLL_S, write_timeout=1.0)
        except (serial.SerialException, OSError, ValueError) as e:
            raise DeviceNotFound(
                f"lidar.port: cannot open {self.port!r}: {e} ({_ports_found(serial)})"
            ) from None
        self._serial = ser
        self._buf = bytearray()
        try:
            self._handshake()
        except BaseException:
            self._close_port()
            raise
        self._stop.clear()
        with self._cond:
            self._pending = None
            self._failure = None
        # A new session: the device may have been power-cycled (its counter restarted
        # near 0) or not (it ran on while closed): the unwrapping starts afresh, and the
        # first scan is placed after the last one seen (_session_stamp_ms). The gap in
        # scans while closed is unknown: the next seq is last + 1.
        if self._last_stamp_ms is not None and self._last_scan_mono is not None:
            self._prev_end = (self._last_stamp_ms, self._last_scan_mono)
        self._last_raw_ms = None
        self._wraps = 0
        self._last_stamp_ms = None
        self._last_scan_mono = None
        self._thread = threading.Thread(target=self._reader, name=f"hokuyo-{self.name}", daemon=True)
        self._thread.start()

    def _handshake(self) -> None:
        """QT, SCIP2.0, VV, PP, II, BM, then MD/ME; raises DeviceNotFound for a device
        that does not talk SCIP 2.0, ConfigError for steps outside its range."""
        not_scip = f"lidar.port: {self.port!r} is not a SCIP 2.0 device"
        try:
            self._command(b"QT")  # stop a stream left running by an earlier client
            self._command(b"SCIP2.0")  # a SCIP 1.1 firmware switches; 2.0 answers with a status
            status, lines = self._command(b"VV")
            if status != b"00":
                raise DeviceNotFound(f"{not_scip} (VV answered status {status!r})")
            self._version = parse_fields(lines)
            status, lines = self._command(b"PP")
            if status != b"00":
                raise DeviceNotFound(f"{not_scip} (PP answered status {status!r})")
            self._params = parse_fields(lines)
            try:
                status, lines = self._command(b"II")
                self._status = parse_fields(lines) if status == b"00" else {}
            except ScipFormatError:
                self._status = {}
        except _NoReply as e:
            raise DeviceNotFound(f"{not_scip} (no answer to {e} within {self.open_timeout_s} s)") from None
        except ScipFormatError as e:
            raise DeviceNotFound(f"{not_scip} ({e})") from None
        try:
            p = {k: int(self._params[k]) for k in ("DMIN", "DMAX", "ARES", "AMIN", "AMAX", "AFRT", "SCAN")}
        except (KeyError, ValueError) as e:
            raise DeviceNotFound(f"{not_scip} (PP lacks a number: {e})") from None
        start = p["AMIN"] if self.start_step is None else self.start_step
        end = p["AMAX"] if self.end_step is None else self.end_step
        for field, step in (("lidar.start_step", start), ("lidar.end_step", end)):
            if not p["AMIN"] <= step <= p["AMAX"]:
                raise ConfigError(field, f"must be in {p['AMIN']}..{p['AMAX']} for this device, got {step}")
        if end < start:
            raise ConfigError("lidar.end_step", f"must be >= start_step {start}, got {end}")
        self._dmin, self._dmax = p["DMIN"], p["DMAX"]
        self._period_ms = 60000.0 / p["SCAN"] if p["SCAN"] > 0 else 25.0
        step_rad = 2.0 * math.pi / p["ARES"]
        self._angle_min = (start - p["AFRT"]) * step_rad
        self._angle_increment = self.cluster * step_rad
        self._fmt = fmt = ScanFormat(start, end, self.cluster, self.intensities)
        try:
            if self._status.get("LASR", "OFF").upper() != "ON":
                status, _ = self._command(b"BM")
                if status not in (b"00", b"02"):  # 02: the laser was on already
                    raise DriverError(f"{self.name}: the laser did not switch on (BM status {status!r})")
            status, _ = self._command(fmt.command())
        except (_NoReply, ScipFormatError) as e:
            raise DriverError(f"{self.name}: {self.port!r} stopped answering during set-up ({e})") from None
        if status != b"00":
            what = "ME (intensities)" if self.intensities else "MD"
            raise DriverError(f"{self.name}: the device refused {what} {fmt.command()!r}: status {status!r}")

    def _command(self, cmd: bytes, timeout_s: float | None = None) -> tuple[bytes, list[bytes]]:
        """Send ``cmd`` and wait for its reply, skipping anything else (the rest of a
        stream): ``(status, data lines)``. Raises ``_NoReply`` after ``timeout_s``
        (default ``open_timeout_s``)."""
        ser = self._serial
        try:
            ser.write(cmd + b"\n")
        except Exception as e:  # pyserial's write errors differ by back end
            raise DeviceNotFound(f"lidar.port: cannot write to {self.port!r}: {e}") from None
        deadline = time.monotonic() + (self.open_timeout_s if timeout_s is None else timeout_s)
        while True:
            end = self._buf.find(b"\n\n")
            while end >= 0:
                message = bytes(self._buf[:end])
                del self._buf[: end + 2]
                lines = message.split(b"\n")
                if lines[0] == cmd and len(lines) >= 2:
                    return parse_status(lines[1]), lines[2:]
                end = self._buf.find(b"\n\n")
            if time.monotonic() > deadline:
                raise _NoReply(cmd.decode("ascii", "replace"))
            try:
                chunk = ser.read(max(ser.in_waiting, 1))
            except Exception as e:
                raise DeviceNotFound(f"lidar.port: {self.port!r} failed while opening: {e}") from None
            self._buf += chunk
            if len(self._buf) > _MAX_MESSAGE_BYTES:
                self._buf.clear()

    def _do_close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        ser = self._serial
        if ser is not None and self._failure is None:
            # stop the stream (and the laser) so the device is left idle; best effort,
            # a port that went away cannot be told anything
            try:
                self._command(b"QT", _QT_TIMEOUT_S)
            except (_NoReply, DriverError, ScipFormatError):
                pass
        self._close_port()

    def _close_port(self) -> None:
        ser, self._serial = self._serial, None
        if ser is not None:
            try:
                ser.close()
            except Exception:  # closing a port that vanished may fail; it is closed either way
                pass

    # ------------------------------------------------------------------ the stream

    def _reader(self) -> None:
        """Read the stream until stopped; a port error ends it as a disconnect, and so
        does anything unexpected: a reader thread that died quietly would leave every
        read to time out, and the silence check with it."""
        try:
            self._read_stream()
        except Exception as e:
            log.exception("%s: the reader thread failed", self.name)
            self._fail(f"{self.name}: the reader of {self.port!r} failed: {type(e).__name__}: {e}")

    def _read_stream(self) -> None:
        ser, fmt = self._serial, self._fmt
        assert ser is not None and fmt is not None
        message_bytes = fmt.message_bytes()
        buf = self._buf
        # the stream was acknowledged: from now on the device sends a scan every period
        last_byte = time.monotonic()
        while not self._stop.is_set():
            # ask for the rest of a whole scan: one read a scan, also over socket://
            # whose in_waiting only says "some"
            want = max(message_bytes - len(buf), 1)
            try:
                chunk = ser.read(max(ser.in_waiting, want))
            except Exception as e:  # SerialException, OSError: the port is gone
                self._fail(f"{self.name}: {self.port!r} went away mid-stream: {e}")
                return
            if not chunk:
                silent_s = time.monotonic() - last_byte
                if self.disconnect_after_s is not None and silent_s > self.disconnect_after_s:
                    # a dead TCP link (no FIN), a cut RS-232 line or a hung device never
                    # raises a read error: without this every read would only time out
                    # and the service would never reopen (and re-handshake) it
                    self._fail(
                        f"{self.name}: {self.port!r} sent nothing for {silent_s:.1f} s while streaming"
                        f" (disconnect_after_s {self.disconnect_after_s}): the link or the device is dead"
                    )
                    return
                continue
            last_byte = mono = time.monotonic()
            buf += chunk
            host_ns = time.time_ns()
            end = buf.find(b"\n\n")
            while end >= 0:
                message = bytes(buf[:end])
                del buf[: end + 2]
                self._on_message(message, host_ns, mono)
                end = buf.find(b"\n\n")
            if len(buf) > _MAX_MESSAGE_BYTES:
                buf.clear()
                self._reject("over 1 MiB without the end of a reply (wrong baud rate or protocol?)")

    def _on_message(self, message: bytes, host_ns: int, mono: float) -> None:
        fmt = self._fmt
        assert fmt is not None
        lines = message.split(b"\n")
        if lines[0][:2] not in (b"MD", b"ME") or len(lines) < 2:
            return  # a late reply to something else: not a scan
        if len(lines) == 2 and lines[1][:2] == b"00":
            return  # the acknowledgement of our MD/ME (when it came after the handshake read)
        try:
            raw_ms, ranges_mm, intensities = decode_scan(lines, fmt)
        except ScipFormatError as e:
            self._reject(str(e))
            return
        stamp_ms = self._session_stamp_ms(raw_ms, mono)
        if self._last_stamp_ms is None:
            seq = self._last_seq + 1
        else:
            seq = self._last_seq + max(1, round((stamp_ms - self._last_stamp_ms) / self._period_ms))
        self._last_stamp_ms, self._last_seq = stamp_ms, seq
        scan = LaserScan(
            angle_min=self._angle_min,
            angle_increment=self._angle_increment,
            ranges_m=ranges_to_m(ranges_mm, self._dmin, self._dmax),
            intensities=(
                np.zeros(0, dtype=np.float32) if intensities is None else intensities.astype(np.float32)
            ),
            stamp_ns=stamp_ms * 1_000_000,
            host_stamp_ns=host_ns,
            seq=seq,
            frame_id=self.frame_id,
        )
        with self._cond:
            self.counters["scans"] += 1
            self._last_scan_mono = mono
            self._put(scan)

    def _session_stamp_ms(self, raw_ms: int, mono: float) -> int:
        """The stamp in ms of a scan whose raw 24-bit timestamp is ``raw_ms``, received
        at ``mono`` (``time.monotonic()`` s).

        Within a session: the counter unwrapped (a step back by over half its range is
        a wrap), plus the session's offset. The first session's offset is 0 (stamps are
        the device's clock). A later session's first scan is put after the last scan of
        the one before by the host's measured gap (at least a scan period): whether the
        device ran on or restarted its counter while closed cannot be told from its
        stamps, so the host's clock bridges the gap.
        """
        if self._last_raw_ms is None:
            if self._prev_end is None:
                self._offset_ms = 0
            else:
                prev_ms, prev_mono = self._prev_end
                gap_ms = max(round((mono - prev_mono) * 1000.0), math.ceil(self._period_ms))
                self._offset_ms = prev_ms + gap_ms - raw_ms
        elif self._last_raw_ms - raw_ms > STAMP_MODULUS_MS // 2:
            self._wraps += 1  # the 24-bit counter went round (every 4.66 h)
        self._last_raw_ms = raw_ms
        return self._offset_ms + self._wraps * STAMP_MODULUS_MS + raw_ms

    def _reject(self, reason: str) -> None:
        with self._cond:
            self.counters["scans_rejected"] += 1
            self._last_reject = reason
            self._put(FrameRejected(f"{self.name}: scan after seq {self._last_seq} rejected: {reason}"))

    def _put(self, item: LaserScan | FrameRejected) -> None:
        """Replace the pending item (holding ``_cond``); an unread scan counts as dropped
        (an unread rejection was counted when it came)."""
        if isinstance(self._pending, LaserScan):
            self.counters["scans_dropped"] += 1
        self._pending = item
        self._cond.notify_all()

    def _fail(self, reason: str) -> None:
        with self._cond:
            self._failure = reason
            if isinstance(self._pending, LaserScan):
                self.counters["scans_dropped"] += 1
            self._pending = None
            self._cond.notify_all()

    def _read(self, timeout_s: float) -> LaserScan:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                if self._failure is not None:
                    raise DeviceDisconnected(self._failure)
                item, self._pending = self._pending, None
                if isinstance(item, FrameRejected):
                    raise item
                if item is not None:
                    return item
                left = deadline - time.monotonic()
                if left <= 0:
                    since = (
                        "no scan yet"
                        if self._last_scan_mono is None
                        else f"last scan {time.monotonic() - self._last_scan_mono:.2f} s ago"
                    )
                    raise FrameTimeout(
                        f"{self.name}: no scan within {timeout_s} s from {self.port} ({since})"
                    )
                self._cond.wait(left)

    # ------------------------------------------------------------------ info

    def counter_values(self) -> dict[str, int]:
        """The counters at one instant: ``scans`` decoded, ``scans_rejected`` (corrupt or
        malformed), ``scans_dropped`` (decoded, then replaced by a newer one before a read)."""
        with self._cond:
            return dict(self.counters)

    def _info(self) -> dict[str, Any]:
        v, p = self._version, self._params
        fmt = self._fmt
        out: dict[str, Any] = {
            "model": p.get("MODL") or v.get("PROD", "unknown"),
            "serial": v.get("SERI", "unknown"),
            "vendor": v.get("VEND"),
            "product": v.get("PROD"),
            "firmware": v.get("FIRM"),
            "protocol": v.get("PROT"),
            "port": self.port,
            "frame_id": self.frame_id,
            "intensities": self.intensities,
            "cluster": self.cluster,
            "disconnect_after_s": self.disconnect_after_s,
            **self.counter_values(),
        }
        for key, name in (
            ("DMIN", "dmin_mm"),
            ("DMAX", "dmax_mm"),
            ("ARES", "ares"),
            ("AMIN", "amin"),
            ("AMAX", "amax"),
            ("AFRT", "afrt"),
            ("SCAN", "scan_rpm"),
        ):
            if key in p:
                out[name] = int(p[key])
        if self._status:
            out["device_status"] = dict(self._status)
        if fmt is not None:
            out.update(
                {
                    "start_step": fmt.start_step,
                    "end_step": fmt.end_step,
                    "n_beams": fmt.n_values,
                    "angle_min": self._angle_min,
                    "angle_increment": self._angle_increment,
                    "scan_period_s": self._period_ms / 1000.0,
                }
            )
        out["last_reject"] = self._last_reject
        return out


def _ports_found(serial) -> str:
    try:
        ports = sorted(p.device for p in serial.tools.list_ports.comports())
    except Exception:  # listing is a courtesy in an error message; never mask the error
        ports = []
    return f"serial ports found: {', '.join(ports)}" if ports else "no serial ports found"
