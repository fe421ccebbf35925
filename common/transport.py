"""Zenoh adapter: the only module in forkpath that imports zenoh.

Key expressions are `forkpath/<drone_id>/<topic>` (`.../command/<sender>` for commands); the topics and
their message types are declared once, in `common.messages` (`MAP`, `PROPOSALS`, `COMMAND`, `STATUS`, `POSE`,
`SIM_STATE`, `SIM_DEPTH`).

A session opens from `TransportConfig` (docs/architecture.md, "Trust on the link"):

- it listens only on `listen` (nothing by default: never Zenoh's implicit `tcp/[::]:0`) and scouts no LAN;
  `mode = "auto"` makes a node that listens a peer (it routes for the nodes connected to it) and a node
  that only connects a client of that node;
- `security = "auto"` is mutual TLS (`"mtls"`) as soon as any endpoint is not loopback or `keys_dir` is
  set; the certificates come from `forkpath keys init` (common.keys) and the certificate's common name is
  the node's role (`identity`). `"none"` (plain TCP) is allowed on loopback only;
- under mTLS a node that listens also enforces Zenoh's access control, generated from the roles by
  `access_control()`: deny by default, each role publishes only its own keys, every certificate may read.
  A node that only connects trusts the node it dialled as far as the CA does (Zenoh's name check is off:
  certificates name roles, not hosts) and applies no rules of its own, so that a hub can relay.

`config_file` names a full Zenoh JSON5 config that replaces all of this (and forkpath's checks with it).

Payloads that fail to decode are logged and counted in `Transport.rejected[topic]`; the callback is
never called with them and the subscriber keeps running.

Every topic is published with the QoS in `TOPIC_QOS` (docs/architecture.md): newest-wins (congestion control
DROP, best effort) for the streams where a newer message replaces an older one, BLOCK and reliable only for
operator commands, and priorities command > heartbeat/status > proposals > map > depth.
"""

from __future__ import annotations

import ipaddress
import json
import logging
import threading
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Generic

import zenoh

from common.config import TRANSPORT_MODES, TRANSPORT_SECURITY, ConfigError, TransportConfig
from common.messages import M, MessageError, Topic, decode, encode

log = logging.getLogger("forkpath.transport")

SECURITY = TRANSPORT_SECURITY
MODES = TRANSPORT_MODES
FIXED_ROLES = ("groundstation", "operator", "viewer")  # common.keys.ROLES; any other certificate name is a drone
# Zenoh's own log (stderr) under mTLS: a refused TLS handshake is a warning of its TLS link; the rest stays quiet.
# RUST_LOG overrides it. Messages that access control drops are dropped silently by Zenoh.
ZENOH_LOG = "error,zenoh_link_tls::unicast=warn"
_zenoh_log_started = False
KEYS_HINT = "make certificates with `forkpath keys init keys` and pass --set transport.keys_dir=keys"


def endpoint_host(endpoint: str) -> str:
    """'tls/192.168.1.10:7447#iface=wlan0' -> '192.168.1.10'; '[::1]' -> '::1'."""
    if "/" not in endpoint:
        raise ConfigError(f"transport endpoint {endpoint!r} is not <protocol>/<host>:<port>")
    address = endpoint.split("/", 1)[1].split("#", 1)[0].split("?", 1)[0]
    host = address.rsplit(":", 1)[0] if ":" in address else address
    return host[1:-1] if host.startswith("[") and host.endswith("]") else host


def is_loopback(endpoint: str) -> bool:
    host = endpoint_host(endpoint)
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name: it may resolve to anything


def resolve_security(cfg: TransportConfig) -> str:
    """'mtls' or 'none' for this config; raises ConfigError for 'none' off loopback."""
    if cfg.security not in SECURITY:
        raise ConfigError(f"transport.security must be one of {SECURITY}, got {cfg.security!r}")
    endpoints = [*cfg.listen, *cfg.connect]
    wide = [e for e in endpoints if not is_loopback(e)]
    if cfg.security == "none":
        if wide:
            raise ConfigError(f"transport.security='none' is allowed on loopback only, not on {wide[0]}; {KEYS_HINT}")
        return "none"
    if cfg.security == "mtls" or wide or cfg.keys_dir or any(e.startswith(("tls/", "quic/")) for e in endpoints):
        return "mtls"
    return "none"


# A quic/ endpoint carries best-effort traffic (every stream but commands: TOPIC_QOS) in QUIC datagrams and reliable
# traffic in a QUIC stream, one TLS connection for both, so that a lost packet loses one message instead of holding
# back the ones behind it. Both ends must agree, so forkpath writes it. (Measured against tls/ over a lossy link:
# docs/results.md "Link faults"; tls/ stays the recommended endpoint.)
QUIC_METADATA = "mixed_rel=1"


def _endpoints(endpoints: list[str], security: str) -> list[str]:
    """The protocol follows the security: tcp/ is written tls/ under mTLS (and tls/ or quic/ without it is an
    error); quic/ endpoints get QUIC_METADATA unless they carry metadata of their own."""
    out = []
    for e in endpoints:
        proto, rest = e.split("/", 1)
        if proto not in ("tcp", "tls", "quic"):
            raise ConfigError(f"transport endpoint {e!r}: only tcp/ (security 'none'), tls/ or quic/ (mtls) are used")
        if proto in ("tls", "quic") and security == "none":
            raise ConfigError(f"transport endpoint {e!r} is {proto.upper()} but transport.security is 'none'")
        if proto == "quic":
            address, _, link_config = rest.partition("#")
            address += "" if "?" in address else f"?{QUIC_METADATA}"
            out.append(f"quic/{address}" + (f"#{link_config}" if link_config else ""))
        else:
            out.append(("tls/" if security == "mtls" else "tcp/") + rest)
    return out


def identity_files(cfg: TransportConfig, identity: str) -> tuple[Path, Path, Path]:
    """(ca.pem, <identity>.pem, <identity>.key) in keys_dir; ConfigError saying how to make them if missing."""
    if not cfg.keys_dir:
        where = next((e for e in [*cfg.listen, *cfg.connect] if not is_loopback(e)), "")
        reason = f"{where} is not loopback, so " if where else ""
        raise ConfigError(f"transport: {reason}the link needs mutual TLS certificates: {KEYS_HINT}")
    d = Path(cfg.keys_dir)
    files = (d / "ca.pem", d / f"{identity}.pem", d / f"{identity}.key")
    missing = [str(f) for f in files if not f.is_file()]
    if missing:
        raise ConfigError(
            f"transport: {', '.join(missing)} not found (add a certificate with "
            f"`forkpath keys add {identity} --dir {d}` on the machine that holds ca.key)"
        )
    return files


def access_control(drones: list[str]) -> dict[str, Any]:
    """Zenoh 1.x `access_control` from the roles, deny by default (subjects: certificate common names).

    - a drone publishes its own map, status, pose (and, in the simulator, sim/*) and nothing else;
    - the ground station publishes proposals, its heartbeat status and commands signed with its name;
    - the operator publishes commands signed with its name;
    - every certificate (viewer included) may subscribe to and receive forkpath/**; no certificate, no link.
    """
    read = ["forkpath/**"]
    publish: dict[str, list[str]] = {
        "groundstation": ["forkpath/*/proposals", "forkpath/groundstation/status", "forkpath/*/command/groundstation"],
        "operator": ["forkpath/*/command/operator"],
    }
    for d in drones:
        publish[d] = [f"forkpath/{d}/{t}" for t in ("map", "status", "pose", "sim/**")]
    names = sorted({*FIXED_ROLES, *drones})
    rules: list[dict[str, Any]] = [
        {
            "id": "read",
            "messages": ["declare_subscriber", "put"],
            "flows": ["egress"],
            "permission": "allow",
            "key_exprs": read,
        },
        {
            "id": "subscribe",
            "messages": ["declare_subscriber"],
            "flows": ["ingress"],
            "permission": "allow",
            "key_exprs": read,
        },
    ]
    subjects = [{"id": f"cn-{n}", "cert_common_names": [n]} for n in names]
    policies: list[dict[str, Any]] = [
        {"id": "everyone-reads", "rules": ["read", "subscribe"], "subjects": [s["id"] for s in subjects]}
    ]
    for name, keys in sorted(publish.items()):
        rules.append(
            {
                "id": f"publish-{name}",
                "messages": ["put"],
                "flows": ["ingress"],
                "permission": "allow",
                "key_exprs": keys,
            }
        )
        policies.append({"id": f"policy-{name}", "rules": [f"publish-{name}"], "subjects": [f"cn-{name}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def roster(cfg: TransportConfig, identity: str) -> list[str]:
    """Drone ids the access control names: this node's own (if a drone), transport.drone_id, and every drone
    certificate in keys_dir (the ground station's folder holds them all; a drone's holds only its own)."""
    from common.keys import names_in

    names = {cfg.drone_id, *names_in(cfg.keys_dir)} | ({identity} if identity not in FIXED_ROLES else set())
    return sorted(n for n in names if n not in FIXED_ROLES)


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
    if len(parts) != 3:
        return DEFAULT_QOS
    name = parts[2]
    if name not in TOPIC_QOS and "/" in name:  # a per-sender key: forkpath/<drone>/command/<sender>
        name = name.rsplit("/", 1)[0]
    return TOPIC_QOS.get(name, DEFAULT_QOS)


def _declare_publisher(session: Any, key: str) -> Any:
    qos = topic_qos(key)
    return session.declare_publisher(
        key,
        congestion_control=zenoh.CongestionControl.DROP if qos.newest_wins else zenoh.CongestionControl.BLOCK,
        priority=qos.priority,
        express=qos.express,
        reliability=zenoh.Reliability.BEST_EFFORT if qos.newest_wins else zenoh.Reliability.RELIABLE,
    )


def zenoh_config(cfg: TransportConfig, role: str = "") -> zenoh.Config:
    """Build the zenoh.Config a TransportConfig describes; `role` is the node's own certificate name."""
    if cfg.config_file:
        path = Path(cfg.config_file)
        if not path.is_file():
            raise ConfigError(f"transport.config_file not found: {path}")
        log.warning("transport.config_file %s replaces forkpath's transport settings and checks", path)
        try:
            return zenoh.Config.from_file(str(path))
        except Exception as exc:  # zenoh raises ZError with the parser's message
            raise ConfigError(f"transport.config_file {path}: {exc}") from None
    if cfg.mode not in MODES:
        raise ConfigError(f"transport.mode must be one of {MODES}, got {cfg.mode!r}")
    security = resolve_security(cfg)
    listen, connect = _endpoints(cfg.listen, security), _endpoints(cfg.connect, security)
    mode = cfg.mode if cfg.mode != "auto" else ("client" if connect and not listen else "peer")
    if mode == "client" and listen:
        raise ConfigError("transport.mode 'client' listens nowhere; remove transport.listen or use mode 'peer'")
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(cfg.multicast_scouting))
    # processes in different network namespaces still share /dev/shm: a link test must turn this off
    conf.insert_json5("transport/shared_memory/enabled", json.dumps(cfg.shared_memory))
    conf.insert_json5("listen/endpoints", json.dumps(listen))  # always explicit: Zenoh's default is tcp/[::]:0
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    identity = cfg.identity or role or cfg.drone_id
    if security == "none":
        log.info("transport: security 'none' (plain TCP, loopback only: %s): no authentication", listen + connect)
        return conf
    ca, cert, key = identity_files(cfg, identity)
    global _zenoh_log_started
    if not _zenoh_log_started:
        zenoh.init_log_from_env_or(ZENOH_LOG)
        _zenoh_log_started = True
    tls = {
        "root_ca_certificate": str(ca),
        "listen_certificate": str(cert),
        "listen_private_key": str(key),
        "connect_certificate": str(cert),
        "connect_private_key": str(key),
        "enable_mtls": True,
        "verify_name_on_connect": False,  # certificates name roles, not hosts; the CA and the rules decide
        "close_link_on_expiration": True,
    }
    conf.insert_json5("transport/link/tls", json.dumps(tls))
    if listen:
        conf.insert_json5("access_control", json.dumps(access_control(roster(cfg, identity))))
    log.info("transport: mutual TLS as %r, listening on %s, connecting to %s", identity, listen, connect)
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

    def __init__(self, cfg: TransportConfig, role: str = "") -> None:
        self.cfg = cfg
        self.identity = cfg.identity or role or cfg.drone_id  # the certificate name; senders of per-sender topics
        self.security = "config_file" if cfg.config_file else resolve_security(cfg)
        try:
            self._session = zenoh.open(zenoh_config(cfg, role))
        except ConfigError:
            raise
        except Exception as exc:  # a refused TLS handshake surfaces here for a client: say where and why
            hint = " (is the node it connects to up, with certificates of the same CA?)" if cfg.connect else ""
            raise ConfigError(f"cannot open zenoh session ({[*cfg.listen, *cfg.connect]}){hint}: {exc}") from None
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
        self.publish_raw(topic.key(msg.header.drone_id, self.identity), encode(msg))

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
        self.subscribe_from(topic, lambda msg, _sender: callback(msg), drone_id)

    def subscribe_from(self, topic: Topic[M], callback: Callable[[M, str], None], drone_id: str | None = None) -> None:
        """Like subscribe, with the sender: the key's last segment on a per-sender topic (access control binds
        it to the publisher's certificate), else ''."""
        key = topic.key(drone_id or self.cfg.drone_id)

        def on_sample(sample: Any) -> None:
            parts = str(sample.key_expr).split("/")
            try:
                msg: M = decode(sample.payload.to_bytes(), topic.message)  # type: ignore[assignment]
                if msg.header.drone_id != parts[1]:
                    raise MessageError(f"drone_id {msg.header.drone_id!r} does not match key {sample.key_expr}")
            except MessageError as exc:
                self.rejected[topic.name] += 1
                log.warning("rejected payload on %s: %s", sample.key_expr, exc)
                return
            self.received[topic.name] += 1
            try:
                callback(msg, parts[-1] if topic.per_sender else "")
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
