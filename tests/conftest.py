"""Shared fixtures: free loopback ports, Zenoh sections for a listener and a connector on
127.0.0.1 (explicit endpoints, multicast off), and a plain Zenoh subscriber that uses
``zenoh.open`` directly, not harvestd's :class:`~service.bus.Bus`, the way any
third-party tool would read the bus.

Every port is the OS's pick for port 0, so test runs can go on side by side.
"""

from __future__ import annotations

import json
import socket
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import zenoh

from service.config import ZenohSection


def pick_free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


@pytest.fixture
def free_port() -> Callable[[], int]:
    """Call it for as many free loopback ports as a test needs."""
    return pick_free_port


@pytest.fixture
def zenoh_pair() -> tuple[ZenohSection, ZenohSection]:
    """``(listener, connector)``: two peer sections on a fresh loopback port, the
    connector pointed at the listener, neither listening anywhere else."""
    ep = endpoint(pick_free_port())
    listener = ZenohSection(mode="peer", listen=[ep], connect=[], multicast=False)
    connector = ZenohSection(mode="peer", listen=[], connect=[ep], multicast=False)
    return listener, connector


def plain_zenoh_config(connect: list[str], listen: list[str] | None = None) -> zenoh.Config:
    """A Zenoh config written by hand, as a third-party subscriber would."""
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"peer"')
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("listen/endpoints", json.dumps(listen or []))
    cfg.insert_json5("connect/endpoints", json.dumps(connect))
    cfg.insert_json5(
        "connect/retry",
        '{"period_init_ms": 50, "period_max_ms": 200, "period_increase_factor": 1.5}',
    )
    return cfg


class PlainSubscriber:
    """A plain ``zenoh.open`` session that collects every JSON sample on a key."""

    def __init__(self, connect: list[str], key: str) -> None:
        self.session = zenoh.open(plain_zenoh_config(connect))
        self.samples: list[tuple[str, dict[str, Any]]] = []
        self.raw: list[bytes] = []
        self._cond = threading.Condition()
        self._sub = self.session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        raw = sample.payload.to_bytes()
        with self._cond:
            self.raw.append(raw)
            self.samples.append((str(sample.key_expr), json.loads(raw)))
            self._cond.notify_all()

    def messages(self, key_suffix: str = "") -> list[dict[str, Any]]:
        with self._cond:
            return [m for k, m in self.samples if k.endswith(key_suffix)]

    def wait_for(
        self, predicate: Callable[[list[dict[str, Any]]], bool], timeout_s: float, key_suffix: str = ""
    ) -> bool:
        """Wait until ``predicate(messages)`` holds; False at the timeout (a bounded loop)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                if predicate([m for k, m in self.samples if k.endswith(key_suffix)]):
                    return True
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.1))

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()


@pytest.fixture
def plain_subscriber():
    """Factory: ``plain_subscriber(connect_endpoints, key)``; closed after the test."""
    made: list[PlainSubscriber] = []

    def make(connect: list[str], key: str) -> PlainSubscriber:
        sub = PlainSubscriber(connect, key)
        made.append(sub)
        return sub

    yield make
    for sub in made:
        sub.close()


@pytest.fixture
def plain_session():
    """Factory: ``plain_session(connect=[...], listen=[...])``, a ``zenoh.open`` session
    of its own (not harvestd's Bus); closed after the test."""
    made: list[zenoh.Session] = []

    def make(connect: list[str] | None = None, listen: list[str] | None = None) -> zenoh.Session:
        session = zenoh.open(plain_zenoh_config(connect or [], listen))
        made.append(session)
        return session

    yield make
    for session in made:
        session.close()


@pytest.fixture
def harvestd_exe() -> str:
    """The installed ``harvestd`` console script of this interpreter's environment."""
    exe = Path(sys.executable).parent / "harvestd"
    if not exe.is_file():
        pytest.fail(f"console script not found at {exe}: run `pip install -e .` first")
    return str(exe)
