"""Zenoh adapter: the only module in forkpath that imports zenoh.

Key expressions are `forkpath/<drone_id>/<topic>`; the topics and their message types are declared
once, in `common.messages` (`MAP`, `PROPOSALS`, `COMMAND`, `STATUS`, `POSE`, `SIM_STATE`, `SIM_DEPTH`).

A session opens from `TransportConfig`: by default an embedded peer with multicast scouting off
(no router); `listen`/`connect` endpoints for Wi-Fi; `mode = "client"` to a zenohd router; or a full
Zenoh JSON5 file in `config_file` (TLS, access control) that replaces the rest.

Payloads that fail to decode are logged and counted in `Transport.rejected[topic]`; the callback is
never called with them and the subscriber keeps running.

Every topic is published with the QoS in `TOPIC_QOS` (docs/architecture.md): newest-wins (congestion control
DROP, best effort) for the streams where a newer message replaces an older one, BLOCK and reliable only for
operator commands, and priorities command > heartbeat/status > proposals > map > depth.
"""

from __future__ import annotations

import json
import logging
import threading
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Generic

import zenoh

from common.config import ConfigError, TransportConfig
from common.messages import M, MessageError, Topic, decode, encode

log = logging.getLogger("forkpath.transport")


@dataclass(frozen=True)
class Qos:
    """How one topic is published. `newest_wins`: congestion control DROP and best effort (a message that
    cannot go out now is dropped, since the next one replaces it); otherwise BLOCK and reliable.
    `express`: sent at once, never batched with others (small, latency-critical messages)."""

    priority: zenoh.Priority
    newest_wins: bool
    express: bool


# Transport policy per topic name (the topics themselves are declared in common.messages). Priorities: the
# operator's command and the heartbeat that keeps the pilot flying go first, then plans, then maps (a few KB),
# then the large depth frames, which never leave the drone. Only a lost command matters: every other stream is
# replaced by its next message within 0.1 s, so queueing an old one behind a lossy link only makes it late.
TOPIC_QOS: dict[str, Qos] = {
    "command": Qos(zenoh.Priority.INTERACTIVE_HIGH, newest_wins=False, express=True),
    "status": Qos(zenoh.Priority.INTERACTIVE_LOW, newest_wins=True, express=True),
    "proposals": Qos(zenoh.Priority.DATA_HIGH, newest_wins=True, express=True),
    "pose": Qos(zenoh.Priority.DATA_HIGH, newest_wins=True, express=True),
    "sim/state": Qos(zenoh.Priority.DATA_HIGH, newest_wins=True, express=True),
    "map": Qos(zenoh.Priority.DATA, newest_wins=True, express=False),
    "sim/depth": Qos(zenoh.Priority.DATA_LOW, newest_wins=True, express=False),
}
DEFAULT_QOS = Qos(zenoh.Priority.DATA, newest_wins=True, express=False)  # raw keys outside the topic table


def topic_qos(key: str) -> Qos:
    """The QoS of a key expression `forkpath/<drone_id>/<topic>`."""
    parts = key.split("/", 2)
    return TOPIC_QOS.get(parts[2], DEFAULT_QOS) if len(parts) == 3 else DEFAULT_QOS


def _declare_publisher(session: Any, key: str) -> Any:
    qos = topic_qos(key)
    return session.declare_publisher(
        key,
        congestion_control=zenoh.CongestionControl.DROP if qos.newest_wins else zenoh.CongestionControl.BLOCK,
        priority=qos.priority,
        express=qos.express,
        reliability=zenoh.Reliability.BEST_EFFORT if qos.newest_wins else zenoh.Reliability.RELIABLE,
    )


def zenoh_config(cfg: TransportConfig) -> zenoh.Config:
    """Build the zenoh.Config a TransportConfig describes."""
    if cfg.config_file:
        path = Path(cfg.config_file)
        if not path.is_file():
            raise ConfigError(f"transport.config_file not found: {path}")
        try:
            return zenoh.Config.from_file(str(path))
        except Exception as exc:  # zenoh raises ZError with the parser's message
            raise ConfigError(f"transport.config_file {path}: {exc}") from None
    if cfg.mode not in ("peer", "client"):
        raise ConfigError(f"transport.mode must be 'peer' or 'client', got {cfg.mode!r}")
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(cfg.mode))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(cfg.multicast_scouting))
    # processes in different network namespaces still share /dev/shm: a link test must turn this off
    conf.insert_json5("transport/shared_memory/enabled", json.dumps(cfg.shared_memory))
    if cfg.listen:
        conf.insert_json5("listen/endpoints", json.dumps(cfg.listen))
    if cfg.connect:
        conf.insert_json5("connect/endpoints", json.dumps(cfg.connect))
    return conf


class LatestOnly(Generic[M]):
    """Keeps only the newest message per drone; consumers always work on fresh data.

    `superseded` counts messages that were replaced before anyone took them (dropped as stale).
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._latest: dict[str, M] = {}
        self.superseded = 0

    def put(self, msg: M) -> None:
        with self._cond:
            if msg.header.drone_id in self._latest:
                self.superseded += 1
            self._latest[msg.header.drone_id] = msg
            self._cond.notify_all()

    def take(self, timeout_s: float | None = None) -> list[M]:
        """Return (and clear) the newest message of each drone, waiting up to timeout_s for one."""
        with self._cond:
            if not self._latest and timeout_s:
                self._cond.wait(timeout_s)
            out = list(self._latest.values())
            self._latest.clear()
            return out

    def peek(self, drone_id: str) -> M | None:
        with self._lock:
            return self._latest.get(drone_id)


class Transport:
    """A Zenoh session with typed publish/subscribe of forkpath messages."""

    def __init__(self, cfg: TransportConfig) -> None:
        self.cfg = cfg
        try:
            self._session = zenoh.open(zenoh_config(cfg))
        except ConfigError:
            raise
        except Exception as exc:
            raise ConfigError(f"cannot open zenoh session: {exc}") from None
        self._publishers: dict[str, Any] = {}
        self._subscribers: list[Any] = []
        self._lock = threading.Lock()
        self.rejected: defaultdict[str, int] = defaultdict(int)
        self.received: defaultdict[str, int] = defaultdict(int)

    def __enter__(self) -> Transport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def publish(self, topic: Topic[M], msg: M) -> None:
        """Publish a message on forkpath/<msg.header.drone_id>/<topic>."""
        if not isinstance(msg, topic.message):
            raise ValueError(f"topic {topic.name!r} carries {topic.message.__name__}, not {type(msg).__name__}")
        self.publish_raw(topic.key(msg.header.drone_id), encode(msg))

    def publish_raw(self, key: str, payload: bytes) -> None:
        """Publish bytes as they are (tests use this to send garbage)."""
        with self._lock:
            pub = self._publishers.get(key)
            if pub is None:
                pub = _declare_publisher(self._session, key)
                self._publishers[key] = pub
        pub.put(payload)

    def subscribe(self, topic: Topic[M], callback: Callable[[M], None], drone_id: str | None = None) -> None:
        """Call `callback(msg)` for every valid message of the topic's type; drone_id '*' for all drones."""
        key = topic.key(drone_id or self.cfg.drone_id)

        def on_sample(sample: Any) -> None:
            try:
                msg: M = decode(sample.payload.to_bytes(), topic.message)  # type: ignore[assignment]
                sender = str(sample.key_expr).split("/")[1]
                if msg.header.drone_id != sender:
                    raise MessageError(f"drone_id {msg.header.drone_id!r} does not match key {sample.key_expr}")
            except MessageError as exc:
                self.rejected[topic.name] += 1
                log.warning("rejected payload on %s: %s", sample.key_expr, exc)
                return
            self.received[topic.name] += 1
            try:
                callback(msg)
            except Exception:  # a consumer bug must not kill the zenoh callback thread silently
                log.exception("subscriber callback for %s failed", key)

        self._subscribers.append(self._session.declare_subscriber(key, on_sample))

    def latest(self, topic: Topic[M], drone_id: str | None = None) -> LatestOnly[M]:
        """Subscribe keeping only the newest message per drone."""
        box: LatestOnly[M] = LatestOnly()
        self.subscribe(topic, box.put, drone_id)
        return box

    def close(self) -> None:
        for sub in self._subscribers:
            try:
                sub.undeclare()
            except Exception:
                pass
        self._subscribers.clear()
        try:
            self._session.close()
        except Exception:
            pass


def loopback_pair_configs(port: int) -> tuple[TransportConfig, TransportConfig]:
    """Two peer configs on 127.0.0.1 that find each other without scouting (for tests and the demo)."""
    a = TransportConfig(listen=[f"tcp/127.0.0.1:{port}"])
    b = TransportConfig(connect=[f"tcp/127.0.0.1:{port}"])
    return a, b
