"""The Zenoh bus: session set-up, key expressions, JSON publishers and subscribers.

Key expressions, one robot a prefix::

    harvestd/<robot>/<camera>/targets     one harvestd.targets/1 per processed frame
    harvestd/<robot>/<camera>/status      harvestd.status/1
    harvestd/<robot>/arm/state            harvestd.arm_state/1
    harvestd/<robot>/arm/events           harvestd.arm_event/1
    harvestd/<robot>/@alive/<node>        liveliness token per running node

Nothing home-made sits between nodes: any Zenoh subscriber, router or tool reads
these keys. Multicast scouting is off unless the config turns it on.
"""

from __future__ import annotations

import json
import logging
import re
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from drivers.errors import ConfigError
from service.config import ZenohSection
from service.messages import ENCODING, MessageError, decode, encode

log = logging.getLogger(__name__)


def targets_key(robot: str, camera: str) -> str:
    return f"harvestd/{robot}/{camera}/targets"


def status_key(robot: str, camera: str) -> str:
    return f"harvestd/{robot}/{camera}/status"


def arm_state_key(robot: str) -> str:
    return f"harvestd/{robot}/arm/state"


def arm_events_key(robot: str) -> str:
    return f"harvestd/{robot}/arm/events"


def alive_key(robot: str, node: str) -> str:
    return f"harvestd/{robot}/@alive/{node}"


def zenoh_error_text(e: BaseException) -> str:
    """Zenoh's error text without its Rust source locations and JSON5 wrapping."""
    text = str(e)
    m = re.search(r'msg: "(.*?)", location', text)
    if m:
        text = m.group(1)
    text = re.sub(r" at /\S+\.rs:\d+\.?", "", text)
    return " ".join(text.split())


def zenoh_config(section: ZenohSection) -> zenoh.Config:
    """A ``zenoh.Config`` from our section; with ``config_file`` (Zenoh's own JSON5),
    only the fields set explicitly in our section override the file."""
    if section.config_file is not None:
        if not section.config_file.is_file():
            raise ConfigError("zenoh.config_file", f"no such file: {section.config_file}")
        try:
            cfg = zenoh.Config.from_file(str(section.config_file))
        except Exception as e:  # zenoh raises ZError with the JSON5 parser's message
            raise ConfigError("zenoh.config_file", f"{section.config_file}: {zenoh_error_text(e)}") from None
        explicit = section.model_fields_set
    else:
        cfg = zenoh.Config()
        explicit = set(ZenohSection.model_fields)

    def put(key: str, value: Any, field: str) -> None:
        try:
            cfg.insert_json5(key, json.dumps(value))
        except Exception as e:
            raise ConfigError(f"zenoh.{field}", f"{value!r}: {zenoh_error_text(e)}") from None

    if "mode" in explicit:
        put("mode", section.mode, "mode")
    if "listen" in explicit:
        put("listen/endpoints", section.listen, "listen")
    if "connect" in explicit:
        put("connect/endpoints", section.connect, "connect")
    if "multicast" in explicit:
        put("scouting/multicast/enabled", section.multicast, "multicast")
    if explicit & {"retry_init_ms", "retry_max_ms"} and section.mode != "router":
        retry = {
            "period_init_ms": section.retry_init_ms,
            "period_max_ms": section.retry_max_ms,
            "period_increase_factor": 1.5,
        }
        put("connect/retry", retry, "retry_init_ms")
    return cfg


class Publisher:
    """Publishes validated JSON messages on one key expression."""

    def __init__(self, pub: zenoh.Publisher) -> None:
        self._pub = pub

    def put(self, msg: dict[str, Any]) -> None:
        self._pub.put(encode(msg), encoding=ENCODING)

    @property
    def matched(self) -> bool:
        """True once at least one remote subscriber is known (puts before are lost)."""
        return bool(self._pub.matching_status.matching)

    def wait_matched(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.matched:
                return True
            time.sleep(0.01)
        return self.matched


class Bus:
    """One node's Zenoh session: publishers, validated subscriptions, liveliness."""

    def __init__(self, section: ZenohSection, robot: str, node: str) -> None:
        self.section = section
        self.robot = robot
        self.node = node
        self._session: zenoh.Session | None = None
        self._declared: list[Any] = []
        self._lock = threading.Lock()

    def open(self) -> Bus:
        cfg = zenoh_config(self.section)
        try:
            self._session = zenoh.open(cfg)
        except Exception as e:
            raise ConfigError("zenoh", f"cannot open a Zenoh session: {zenoh_error_text(e)}") from None
        self._declared.append(
            self._session.liveliness().declare_token(alive_key(self.robot, self.node))
        )
        return self

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise RuntimeError("bus is not open")
        return self._session

    def publisher(self, key: str) -> Publisher:
        pub = self.session.declare_publisher(key, encoding=ENCODING)
        self._declared.append(pub)
        return Publisher(pub)

    def subscribe(
        self,
        key: str,
        on_message: Callable[[dict[str, Any], zenoh.Sample], None],
        on_error: Callable[[MessageError, zenoh.Sample], None] | None = None,
        expected: str | None = None,
    ) -> None:
        """Call ``on_message(msg, sample)`` for every valid message on ``key``; invalid
        ones go to ``on_error(error, sample)`` (never silently dropped)."""

        def cb(sample: zenoh.Sample) -> None:
            try:
                msg = decode(sample.payload.to_bytes(), expected)
            except MessageError as e:
                if on_error is not None:
                    on_error(e, sample)
                else:
                    log.warning("%s: dropped invalid message: %s", sample.key_expr, e)
                return
            on_message(msg, sample)

        self._declared.append(self.session.declare_subscriber(key, cb))

    def close(self) -> None:
        with self._lock:
            for d in reversed(self._declared):
                try:
                    d.undeclare()
                except Exception:  # already gone with a dying session
                    pass
            self._declared.clear()
            if self._session is not None:
                self._session.close()
                self._session = None

    def __enter__(self) -> Bus:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()
