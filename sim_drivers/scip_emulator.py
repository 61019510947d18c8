"""``ScipEmulator``: a Hokuyo SCIP 2.0 LiDAR on a pty (or on 127.0.0.1 TCP) for tests.

It lets the real pyserial client in :mod:`drivers.hokuyo` run without a device: the
emulator holds the master side of ``os.openpty()`` (raw, via ``tty.setraw``) and the
driver opens :attr:`ScipEmulator.slave_path` with ``serial.Serial`` as it would
``/dev/ttyACM0``; with ``tcp=True`` it listens on ``127.0.0.1`` instead and the driver
opens :attr:`ScipEmulator.url` (``socket://127.0.0.1:PORT``), as for the Ethernet
models. It answers QT, SCIP2.0, VV, PP, II, BM and MD/ME (streaming one scan every
``60 / SCAN`` seconds, the scan count respected, the echo counting down); any other
command gets status ``0E``. The encoder here is written independently of the
driver's decoder, so a test that passes checks both against the protocol.

Scans come from a :class:`sim_drivers.lidar.SimLidar` (or its config, e.g.
``{"profile": "corn", "seed": 0}``), whose 1081 beams are steps AMIN 0 .. AMAX 1080,
or from a callable ``ranges(seq) -> (AMAX - AMIN + 1,)`` metres. Scan ``seq`` counts
the scans the emulator has made while streaming (0, 1, 2, ...) and its timestamp is
``timestamp_start_ms + seq * 60000 // SCAN`` modulo 2**24, the device's 24-bit
millisecond counter. NaN (no return) is sent as ``error_code`` (default 1, under
DMIN, as the device's error codes are); ranges are whole millimetres. With a cluster
over 1 a value is the shortest return of its group, as the device reports. ME
intensities come from a callable ``intensities(seq)`` or :func:`default_intensity`.

Faults: ``corrupt_scans`` (the sum of one data line of those scans is wrong),
``stall_after`` (after that scan it sends and answers nothing until :meth:`resume`),
``vanish_after`` (after that scan it closes its side: the port goes away),
``silent`` (never answers: not a SCIP device); :meth:`power_cycle` restarts the
device (stream and laser off, scan count and clock from a new start, a TCP client
dropped). The thread stops by itself on
:meth:`close`, after a vanish, and after ``max_scans`` scans sent; :meth:`close`
joins it and closes every descriptor.
"""

from __future__ import annotations

import errno
import os
import select
import socket
import threading
import time
import tty
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np

#: UTM-30LX answers (NOTES.md, "Hokuyo SCIP 2.0")
UTM_30LX_PARAMS: dict[str, Any] = {
    "MODL": "UTM-30LX",
    "DMIN": 23,
    "DMAX": 60000,
    "ARES": 1440,
    "AMIN": 0,
    "AMAX": 1080,
    "AFRT": 540,
    "SCAN": 2400,
}
UTM_30LX_VERSION: dict[str, str] = {
    "VEND": "Hokuyo Automatic Co.,Ltd.",
    "PROD": "SOKUIKI Sensor TOP-URG UTM-30LX",
    "FIRM": "1.1.0(emulated)",
    "PROT": "SCIP 2.0",
    "SERI": "H0000000",
}

#: an unanswered output buffer past this drops the next scans (a device's USB buffer
#: is finite too); they are counted in :attr:`ScipEmulator.scans_unsent`
_OUT_LIMIT = 256 * 1024
_IDLE_POLL_S = 0.02


def _sum_char(data: bytes) -> bytes:
    """SCIP 2.0 sum: low 6 bits of the byte sum, plus 0x30."""
    return bytes([(sum(data) & 0x3F) + 0x30])


def _encode(values: np.ndarray, n_chars: int) -> np.ndarray:
    """``(N,)`` ints -> ``(N, n_chars)`` uint8 SCIP characters, most significant first."""
    v = np.asarray(values, dtype=np.int64)
    shifts = 6 * np.arange(n_chars - 1, -1, -1)
    return (((v[:, None] >> shifts) & 0x3F) + 0x30).astype(np.uint8)


def default_intensity(ranges_m: np.ndarray) -> np.ndarray:
    """``(N,)`` int64 ME intensities of ranges ``(N,)`` metres when no callable is given:
    ``round(6000 / (1 + r))``, brighter near, 0 where there is no return."""
    r = np.asarray(ranges_m, dtype=np.float64)
    return np.where(np.isfinite(r), np.rint(6000.0 / (1.0 + np.nan_to_num(r))), 0).astype(np.int64)


class ScipEmulator:
    """A SCIP 2.0 device on a pty or on loopback TCP (see the module docstring).

    Args:
        source: a :class:`~sim_drivers.lidar.SimLidar`, its config dict, or a callable
            ``ranges(seq) -> (AMAX - AMIN + 1,)`` metres (NaN: no return). Default:
            ``SimLidar(profile="corn", seed=0)``.
        intensities: callable ``intensities(seq) -> (AMAX - AMIN + 1,)`` counts for ME.
        params, version: override PP (``MODL``, ``DMIN`` ...) and VV (``VEND`` ...) fields.
        timestamp_start_ms: the device clock at scan 0 (near 2**24 to test the wrap).
        max_scans: stop (thread ends, the device goes silent) after this many scans sent.
        corrupt_scans: seqs whose data line ``corrupt_line`` gets a wrong sum.
        stall_after / vanish_after: the seq after which it stalls / goes away.
        silent: never answer anything.
        laser_on: the laser's state at power-up (MD switches it on, QT off).
        tcp: serve ``socket://127.0.0.1:PORT`` instead of a pty.
        error_code: the range value sent for NaN.
    """

    def __init__(
        self,
        source: Any = None,
        intensities: Callable[[int], np.ndarray] | None = None,
        *,
        params: dict[str, Any] | None = None,
        version: dict[str, str] | None = None,
        timestamp_start_ms: int = 0,
        max_scans: int | None = None,
        corrupt_scans: Iterable[int] = (),
        corrupt_line: int = 0,
        stall_after: int | None = None,
        vanish_after: int | None = None,
        silent: bool = False,
        laser_on: bool = False,
        tcp: bool = False,
        error_code: int = 1,
    ) -> None:
        self.params = {**UTM_30LX_PARAMS, **(params or {})}
        self.version = {**UTM_30LX_VERSION, **(version or {})}
        self.n_steps = int(self.params["AMAX"]) - int(self.params["AMIN"]) + 1
        self._source = source if source is not None else {"profile": "corn", "seed": 0}
        self._intensities = intensities
        self._ranges: Callable[[int], np.ndarray] | None = None
        self.timestamp_start_ms = int(timestamp_start_ms)
        self.max_scans = max_scans
        self.corrupt_scans = set(corrupt_scans)
        self.corrupt_line = corrupt_line
        self.stall_after = stall_after
        self.vanish_after = vanish_after
        self.silent = silent
        self.laser_on = laser_on
        self._laser_at_power_up = laser_on
        self.tcp = tcp
        self.error_code = error_code
        self.period_s = 60.0 / float(self.params["SCAN"])

        #: every command line received, in order (without its LF)
        self.commands: list[str] = []
        #: seqs of the scans sent, in order
        self.sent_seqs: list[int] = []
        self.scans_unsent = 0
        self._seq = 0
        self._stream: dict[str, Any] | None = None
        self._stalled = False
        self._vanished = False
        self._master: int | None = None
        self._slave: int | None = None
        self._slave_path: str | None = None
        self._listener: socket.socket | None = None
        self._client: socket.socket | None = None
        self._port = 0
        self._out = bytearray()
        self._inbuf = bytearray()
        self._closing = threading.Event()
        self._vanish_request = threading.Event()
        # power_cycle()'s new clock start, applied by the thread (it owns the buffers)
        self._power_cycle_to: int | None = None
        self.power_cycles = 0
        self._cond = threading.Condition()
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> ScipEmulator:
        """Build the scan source, open the pty (or the listening socket), start the thread."""
        if self._thread is not None:
            return self
        self._ranges = self._make_source(self._source)
        first = np.asarray(self._ranges(0))
        if first.shape != (self.n_steps,):
            raise ValueError(f"ScipEmulator: source gives {first.shape} ranges, expected ({self.n_steps},)")
        if self.tcp:
            self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._listener.bind(("127.0.0.1", 0))
            self._listener.listen(1)
            self._listener.setblocking(False)
            self._port = self._listener.getsockname()[1]
        else:
            self._master, self._slave = os.openpty()
            tty.setraw(self._slave)
            # the emulator keeps the slave open so that the master never sees "no
            # reader" (EIO) while the driver is closed between tests or reconnects
            self._slave_path = os.ttyname(self._slave)
            os.set_blocking(self._master, False)
        self._thread = threading.Thread(target=self._run, name="scip-emulator", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop the thread (joined) and close every descriptor; safe to call twice."""
        self._closing.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            if self._thread.is_alive():
                raise RuntimeError("ScipEmulator: thread did not stop")
            self._thread = None
        self._close_link()

    def __enter__(self) -> ScipEmulator:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def slave_path(self) -> str:
        """The pty's device path (``/dev/pts/N``) for ``serial.Serial``."""
        if self._slave_path is None:
            raise RuntimeError("ScipEmulator: not started on a pty (start() it; tcp=False)")
        return self._slave_path

    @property
    def url(self) -> str:
        """Where a driver connects: ``socket://127.0.0.1:PORT`` (tcp) or the pty path."""
        return f"socket://127.0.0.1:{self._port}" if self.tcp else self.slave_path

    # ------------------------------------------------------------------ faults and state

    def stall(self) -> None:
        """Send and answer nothing (commands are still recorded) until :meth:`resume`."""
        with self._cond:
            self._stalled = True

    def resume(self) -> None:
        with self._cond:
            self._stalled = False

    def vanish(self, timeout_s: float = 2.0) -> None:
        """Close the device side now, as an unplugged cable does; waits for it."""
        if not self.running:  # stopped by itself (max_scans): nothing else touches the link
            self._do_vanish()
            return
        self._vanish_request.set()
        if not self.wait_for(lambda: self._vanished, timeout_s):
            raise RuntimeError("ScipEmulator: the thread did not vanish in time")

    def power_cycle(self, timestamp_start_ms: int = 0, timeout_s: float = 3.0) -> None:
        """Restart the device as switching it off and on does: the stream stops, the
        laser is as at power-up, unsent output and half-received commands are lost, a
        TCP client is dropped, and the scan count restarts at 0 with the clock at
        ``timestamp_start_ms``. The pty stays (a device that comes back on the same
        path); faults set up front stay as they were. Waits until it is done."""
        with self._cond:
            self._power_cycle_to = int(timestamp_start_ms)
            done = self.power_cycles + 1
        if not self.running:
            self._apply_power_cycle()
        elif not self.wait_for(lambda: self.power_cycles >= done, timeout_s):
            raise RuntimeError("ScipEmulator: the thread did not power-cycle in time")

    def _apply_power_cycle(self) -> None:
        with self._cond:
            start, self._power_cycle_to = self._power_cycle_to, None
        if start is None:
            return
        if self.tcp and self._client is not None:
            self._drop_client()
        self._out.clear()
        self._inbuf.clear()
        with self._cond:
            self._stream = None
            self._stalled = False
            self.laser_on = self._laser_at_power_up
            self._seq = 0
            self.timestamp_start_ms = start
            self.power_cycles += 1
            self._cond.notify_all()

    @property
    def streaming(self) -> bool:
        """True while a MD/ME command is streaming."""
        with self._cond:
            return self._stream is not None

    @property
    def running(self) -> bool:
        """True while the emulator's thread runs."""
        return self._thread is not None and self._thread.is_alive()

    def wait_for(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        """Wait until ``predicate()`` holds (checked at every event); False at the timeout."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not predicate():
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.05))
        return True

    def scan_stamp_ms(self, seq: int) -> int:
        """The 24-bit device timestamp of scan ``seq``."""
        return (self.timestamp_start_ms + seq * 60000 // int(self.params["SCAN"])) % (1 << 24)

    # ------------------------------------------------------------------ the device

    def _make_source(self, source: Any) -> Callable[[int], np.ndarray]:
        if callable(source) and not hasattr(source, "scan_at"):
            return source
        if isinstance(source, dict):
            from sim_drivers.lidar import SimLidar

            source = SimLidar(**{**source, "realtime": False})
        if not hasattr(source, "scan_at"):
            raise TypeError(
                f"ScipEmulator: source must be a SimLidar, its config or a callable, got {source!r}"
            )
        lidar = source
        lidar.ground_truth(0)  # the one cast, before streaming starts
        return lambda seq: lidar.scan_at(seq).ranges_m

    def _run(self) -> None:
        next_due = 0.0
        while not self._closing.is_set():
            if self._vanish_request.is_set():
                self._do_vanish()
                return
            if self._power_cycle_to is not None:
                self._apply_power_cycle()
            fd = self._link_fd()
            now = time.monotonic()
            with self._cond:
                streaming = self._stream is not None and not self._stalled
            wait = max(0.0, min(next_due - now, _IDLE_POLL_S)) if streaming else _IDLE_POLL_S
            if fd is None:
                time.sleep(wait)
                continue
            want_write = bool(self._out) and self._connected()
            try:
                readable, writable, _ = select.select([fd], [fd] if want_write else [], [], wait)
            except (OSError, ValueError):
                readable, writable = [], []
            if readable:
                self._on_readable()
            if writable:
                self._flush()
            now = time.monotonic()
            with self._cond:
                stream = self._stream if not self._stalled else None
                if stream is not None and stream["fresh"]:
                    stream["fresh"] = False
                    next_due = now + self.period_s  # the first scan one period after MD
                    continue
            if stream is not None and now >= next_due:
                sent = self._emit_scan(stream)
                next_due += self.period_s
                if next_due < now:  # behind by a whole period (a stall, a busy host): resync
                    next_due = now + self.period_s
                if sent is not None:
                    if self.max_scans is not None and len(self.sent_seqs) >= self.max_scans:
                        self._drain(1.0)
                        return
                    if self.vanish_after is not None and sent >= self.vanish_after:
                        self._drain(1.0)
                        self._do_vanish()
                        return
                    if self.stall_after is not None and sent >= self.stall_after:
                        with self._cond:
                            self._stalled = True
                            self.stall_after = None
                            self._cond.notify_all()

    def _drain(self, timeout_s: float) -> None:
        """Write out what is buffered (bounded), so the last scan reaches the driver."""
        deadline = time.monotonic() + timeout_s
        while self._out and self._connected() and time.monotonic() < deadline:
            fd = self._link_fd()
            try:
                _, w, _ = select.select([], [fd], [], 0.02)
            except (OSError, ValueError):
                return
            if w:
                self._flush()

    # -- the link: a pty master, or a TCP client socket

    def _link_fd(self) -> int | None:
        if self.tcp:
            if self._client is not None:
                return self._client.fileno()
            return self._listener.fileno() if self._listener is not None else None
        return self._master

    def _connected(self) -> bool:
        return self._client is not None if self.tcp else self._master is not None

    def _on_readable(self) -> None:
        if self.tcp and self._client is None:
            try:
                self._client, _ = self._listener.accept()
                self._client.setblocking(False)
            except OSError:
                pass
            return
        try:
            data = self._client.recv(4096) if self.tcp else os.read(self._master, 4096)
        except BlockingIOError:
            return
        except OSError as e:
            if e.errno != errno.EIO:  # EIO: no slave open; cannot happen while we hold one
                raise
            return
        if not data:
            if self.tcp:  # the client went: a real device stops streaming
                self._drop_client()
            return
        self._inbuf += data
        while True:
            cut = min((i for i in (self._inbuf.find(b"\n"), self._inbuf.find(b"\r")) if i >= 0), default=-1)
            if cut < 0:
                break
            line = bytes(self._inbuf[:cut]).decode("ascii", "replace")
            del self._inbuf[: cut + 1]
            if line:  # CR LF leaves an empty line between: not a command
                self._on_command(line)
        if len(self._inbuf) > 4096:
            self._inbuf.clear()

    def _drop_client(self) -> None:
        with self._cond:
            self._stream = None
            self._cond.notify_all()
        if self._client is not None:
            self._client.close()
            self._client = None
        self._out.clear()

    def _flush(self) -> None:
        try:
            n = self._client.send(self._out) if self.tcp else os.write(self._master, self._out)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            if self.tcp:
                self._drop_client()
            return
        del self._out[:n]

    def _send(self, data: bytes) -> None:
        self._out += data
        self._flush()

    def _do_vanish(self) -> None:
        self._close_link()
        with self._cond:
            self._vanished = True
            self._stream = None
            self._cond.notify_all()

    def _close_link(self) -> None:
        """Close the device side: the client and listener, or the pty master and the
        slave held open (so the path disappears and a reopen finds nothing)."""
        if self._client is not None:
            self._client.close()
            self._client = None
        if self._listener is not None:
            self._listener.close()
            self._listener = None
        if self._master is not None:
            os.close(self._master)
            self._master = None
        if self._slave is not None:
            os.close(self._slave)
            self._slave = None

    # -- commands

    def _reply(self, echo: str, status: str, lines: Iterable[str] = ()) -> None:
        out = echo.encode() + b"\n" + status.encode() + _sum_char(status.encode()) + b"\n"
        for line in lines:
            out += line.encode() + b"\n"
        self._send(out + b"\n")

    @staticmethod
    def _field_lines(fields: dict[str, Any]) -> list[str]:
        # the sum covers "KEY:value", not the ";"
        return [f"{k}:{v};" + _sum_char(f"{k}:{v}".encode()).decode() for k, v in fields.items()]

    def _on_command(self, line: str) -> None:
        with self._cond:
            self.commands.append(line)
            stalled = self._stalled
            self._cond.notify_all()
        if self.silent or stalled:
            return
        if line.startswith("SCIP2.0"):
            self._reply(line, "00")
            return
        name = line[:2]
        if name == "QT":
            with self._cond:
                self._stream = None
                self.laser_on = False
                self._cond.notify_all()
            self._reply(line, "00")
        elif name == "VV":
            self._reply(line, "00", self._field_lines(self.version))
        elif name == "PP":
            self._reply(line, "00", self._field_lines(self.params))
        elif name == "II":
            status = {
                "MODL": self.params["MODL"],
                "LASR": "ON" if self.laser_on else "OFF",
                "SCSP": f"Initial({self.params['SCAN']})[rpm]",
                "MESM": "Measuring by Scan Mode" if self._stream else "Idle",
                "SBPS": "USB only",
                "TIME": f"{self.scan_stamp_ms(self._seq):06X}",
                "STAT": "Sensor works well.",
            }
            self._reply(line, "00", self._field_lines(status))
        elif name == "BM":
            was_on, self.laser_on = self.laser_on, True
            self._reply(line, "02" if was_on else "00")
        elif name in ("MD", "ME"):
            self._start_stream(line)
        else:
            self._reply(line, "0E")  # not a command this device knows

    def _start_stream(self, line: str) -> None:
        params = line[2:15]
        # the parameter error statuses of SCIP 2.0: 01 start, 02 end, 03 cluster,
        # 06 interval, 07 scan count not numeric; 04 a step out of range; 05 end < start
        for status, lo, hi in (("01", 0, 4), ("02", 4, 8), ("03", 8, 10), ("06", 10, 11), ("07", 11, 13)):
            part = params[lo:hi]
            if len(part) != hi - lo or not part.isdigit():
                self._reply(line, status)
                return
        start, end, cluster = int(params[0:4]), int(params[4:8]), int(params[8:10])
        interval, count = int(params[10]), int(params[11:13])
        if not int(self.params["AMIN"]) <= start <= int(self.params["AMAX"]) or end > int(
            self.params["AMAX"]
        ):
            self._reply(line, "04")
            return
        if end < start:
            self._reply(line, "05")
            return
        self.laser_on = True
        self._reply(line, "00")
        with self._cond:
            self._stream = {
                "kind": line[:2],
                "head": line[:13],
                "tail": line[15:],  # the optional string after the parameters, echoed back
                "start": start,
                "end": end,
                "cluster": max(cluster, 1),
                "interval": interval,
                "remaining": count,
                "forever": count == 0,
                "made": 0,
                "fresh": True,
            }
            self._cond.notify_all()

    # -- scans

    def _emit_scan(self, stream: dict[str, Any]) -> int | None:
        """Make the next scan of ``stream``; returns its seq if it was sent."""
        seq = self._seq
        self._seq += 1
        made = stream["made"]
        stream["made"] += 1
        if made % (stream["interval"] + 1):
            return None  # skipped by the scan interval
        if not stream["forever"]:
            stream["remaining"] -= 1
        message = self._scan_message(stream, seq)
        with self._cond:
            if not stream["forever"] and stream["remaining"] <= 0 and self._stream is stream:
                self._stream = None
            if len(self._out) > _OUT_LIMIT or not self._connected():
                self.scans_unsent += 1
                self._cond.notify_all()
                return None
            self.sent_seqs.append(seq)
            self._cond.notify_all()
        self._send(message)
        return seq

    def _scan_message(self, stream: dict[str, Any], seq: int) -> bytes:
        amin = int(self.params["AMIN"])
        lo, hi, cluster = stream["start"] - amin, stream["end"] - amin + 1, stream["cluster"]
        ranges = np.asarray(self._ranges(seq), dtype=np.float64)[lo:hi]
        n = -(-len(ranges) // cluster)
        padded = np.full(n * cluster, np.nan)
        padded[: len(ranges)] = ranges
        groups = padded.reshape(n, cluster)
        with np.errstate(invalid="ignore"):
            nearest = np.where(np.isnan(groups), np.inf, groups).argmin(axis=1)
        values = groups[np.arange(n), nearest]  # the shortest return of each group (NaN if none)
        mm = np.where(np.isfinite(values), np.rint(np.nan_to_num(values) * 1000.0), self.error_code)
        mm = np.clip(mm, 0, (1 << 18) - 1).astype(np.int64)
        chars = _encode(mm, 3)
        if stream["kind"] == "ME":
            if self._intensities is not None:
                all_i = np.asarray(self._intensities(seq), dtype=np.float64)[lo:hi]
            else:
                all_i = default_intensity(ranges).astype(np.float64)
            pad_i = np.zeros(n * cluster)
            pad_i[: len(all_i)] = all_i
            inten = pad_i.reshape(n, cluster)[np.arange(n), nearest]
            inten = np.clip(np.rint(inten), 0, (1 << 18) - 1).astype(np.int64)
            chars = np.concatenate([chars, _encode(inten, 3)], axis=1)
        data = chars.tobytes()
        remaining = 0 if stream["forever"] else max(stream["remaining"], 0)
        echo = f"{stream['head']}{remaining:02d}{stream['tail']}".encode()
        stamp = _encode(np.array([self.scan_stamp_ms(seq)]), 4).tobytes()
        out = bytearray(echo + b"\n99" + _sum_char(b"99") + b"\n" + stamp + _sum_char(stamp) + b"\n")
        for i, at in enumerate(range(0, len(data), 64)):
            block = data[at : at + 64]
            total = _sum_char(block)
            if seq in self.corrupt_scans and i == self.corrupt_line:
                total = bytes([((total[0] - 0x30 + 1) & 0x3F) + 0x30])  # any other sum will do
            out += block + total + b"\n"
        return bytes(out + b"\n")
