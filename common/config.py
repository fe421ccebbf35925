"""Typed configuration for every forkpath node, in one place.

Each section is a dataclass; each field has a default and a one-line reason (`why`). A config is
loaded from an optional TOML file and then `--set section.key=value` overrides. Unknown sections or
keys, and values of the wrong type, raise `ConfigError` with the offending key named.

`forkpath <cmd> --print-config` (see common.cli) prints the effective config as TOML.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar


class ConfigError(ValueError):
    """Bad configuration: unknown key, wrong type, unreadable file."""


def opt(default: Any, why: str) -> Any:
    """A config field with a default and a one-line reason, shown by `--print-config`."""
    if isinstance(default, list | dict):
        return dataclasses.field(default_factory=lambda: type(default)(default), metadata={"why": why})
    return dataclasses.field(default=default, metadata={"why": why})


@dataclass
class TransportConfig:
    mode: str = opt(
        "auto", "zenoh mode: 'auto' (peer if it listens, else a client of the node it connects to), 'peer', 'client'"
    )
    listen: list[str] = opt([], "endpoints to listen on, e.g. ['tls/0.0.0.0:7447'] on the drone; none by default")
    connect: list[str] = opt([], "endpoints to connect to, e.g. ['tls/192.168.1.10:7447'] (the drone)")
    security: str = opt(
        "auto", "'auto' (mtls unless every endpoint is loopback and no keys_dir), 'mtls', or 'none' (loopback only)"
    )
    keys_dir: str = opt("", "folder from `forkpath keys init`: ca.pem and this node's <identity>.pem/.key")
    identity: str = opt("", "certificate (role) this node presents; empty = the node's own (drone_id, groundstation)")
    multicast_scouting: bool = opt(False, "off by default so tests and the demo never leak onto the LAN")
    shared_memory: bool = opt(
        True, "large payloads between processes of one machine go through /dev/shm; off to force the network"
    )
    config_file: str = opt("", "full Zenoh JSON5 config file; replaces the fields above (forkpath's checks too)")
    drone_id: str = opt("drone1", "first segment after 'forkpath/' in every key expression")


@dataclass
class MapConfig:
    rows: int = opt(128, "ego-window height in cells (the paper's input size)")
    cols: int = opt(128, "ego-window width in cells")
    resolution_m: float = opt(0.05, "cell size; 128 x 0.05 m = 6.4 m window, a few seconds of flight")
    flight_height_m: float = opt(1.0, "height above the floor of the horizontal slice the map is cut at")
    height_band_m: float = opt(0.3, "points within +-band/2 of the flight height count as obstacles")
    world_size_m: float = opt(40.0, "side of the world-fixed rolling grid that holds the log-odds")
    p_hit: float = opt(0.7, "OctoMap default sensor model: probability of occupancy on a hit")
    p_miss: float = opt(0.4, "OctoMap default: probability on a pass-through (miss)")
    p_min: float = opt(0.12, "OctoMap default lower clamp")
    p_max: float = opt(0.97, "OctoMap default upper clamp")
    p_occupied: float = opt(0.5, "cells above this probability are occupied, below free, unknown if never seen")
    max_range_m: float = opt(6.0, "depth beyond this is not trusted; no-return pixels clear to this range")
    publish_hz: float = opt(10.0, "map publication rate (ground station plans at this rate)")
    track_length: int = opt(200, "past poses kept for the track channel")
    pose_max_gap_s: float = opt(
        0.0, "depth frames with no pose within this gap are dropped; 0 = two periods of the poses' own rate"
    )
    pose_extrapolate_s: float = opt(
        0.035,
        "a live frame up to this much newer than the newest pose takes it extrapolated from the newest two "
        "(0: it waits for the next pose; 35 ms covers one period of a 30 Hz pose stream)",
    )
    camera_clock_offset_s: float = opt(
        0.0, "added to camera stamps to bring them into the pose clock (replay estimates it when they disagree)"
    )
    hit_max_range_m: float = opt(2.5, "farther returns bound free space but mark no obstacle (stereo error ~ z^2)")
    free_margin_per_m2: float = opt(
        0.007, "free rays stop this * range^2 short of a return (~2 sigma of D435 depth error)"
    )
    pixel_stride: int = opt(
        4, "use every Nth depth row and column: 4 at 848x480 is ~1 cell at max range, 16x less work"
    )
    clear_no_return: bool = opt(
        False, "treat 0 (no data) pixels as free to max range; off: RealSense also gives 0 too close"
    )
    min_valid_fraction: float = opt(0.02, "frames with fewer valid depth pixels are skipped and counted (lens covered)")
    pose_max_speed_m_s: float = opt(10.0, "poses implying a faster jump from the previous one are rejected")


@dataclass
class CameraConfig:
    preset: str = opt("d435", "'d435' (848x480, ~87 deg) or 'd415' (~65 deg, as in the paper)")
    width_px: int = opt(848, "depth stream width")
    height_px: int = opt(480, "depth stream height")
    fps: int = opt(30, "depth stream rate")
    depth_scale_m: float = opt(0.001, "metres per depth unit (RealSense default 1 mm)")
    pitch_rad: float = opt(0.0, "camera pitch up from the body's forward axis")
    min_range_m: float = opt(0.2, "closer returns are dropped (the sensor's minimum z)")
    max_range_m: float = opt(8.0, "farther returns are reported as 0 (no data)")
    noise: bool = opt(True, "simulate depth noise and dropouts")
    hfov_deg: float = opt(0.0, "horizontal field of view; 0 = the preset's (d435 87 deg, d415 65 deg)")
    noise_rel: float = opt(0.001, "depth noise sigma per metre of depth (sigma = rel*z + stereo*z^2)")
    noise_stereo_per_m: float = opt(0.0035, "stereo term of the noise sigma (subpixel / (fx * baseline)), 1/m")
    edge_dropout: float = opt(0.5, "probability a pixel at a depth discontinuity returns no data")
    edge_jump_rel: float = opt(0.05, "relative depth jump to a neighbour that marks a pixel as an edge")
    grazing_max_deg: float = opt(80.0, "surfaces seen more obliquely than this (from the normal) return no data")
    random_dropout: float = opt(0.002, "probability any pixel returns no data")
    serial: str = opt("", "live camera: serial number to open; empty = the first camera found")
    filters: list[str] = opt(
        [], "live/playback SDK post-processing: decimation, threshold, spatial, temporal, hole_filling"
    )


@dataclass
class AutopilotConfig:
    onboard_port: int = opt(14540, "UDP port the onboard MAVSDK listens on (PX4 SITL onboard link)")
    onboard_host: str = opt("127.0.0.1", "host the onboard link sends to")
    gcs_port: int = opt(0, "UDP port of a GCS (QGroundControl uses 14550); 0 = no GCS link")
    gcs_host: str = opt("127.0.0.1", "host the GCS link sends to")
    local_port: int = opt(0, "UDP port the autopilot sends from; 0 = any free port")
    gcs_local_port: int = opt(0, "UDP port the GCS link sends from (PX4 SITL: 18570); 0 = any free port")
    sim_rate_hz: float = opt(250.0, "fixed internal dynamics step rate")
    state_hz: float = opt(100.0, "rate of true-state publication on forkpath/<id>/sim/state")
    publish_state: bool = opt(True, "`forkpath autopilot` publishes the true state on Zenoh sim/state")
    home_lat_deg: float = opt(47.397742, "latitude of the local NED origin (PX4 SITL default)")
    home_lon_deg: float = opt(8.545594, "longitude of the local NED origin")
    home_alt_m: float = opt(488.0, "altitude AMSL of the local NED origin")


@dataclass
class PilotConfig:
    max_speed_m_s: float = opt(
        1.8, "cruise speed along a trajectory where the checked path, its turns and the camera allow (indoors 1-2)"
    )
    max_accel_m_s2: float = opt(1.5, "acceleration and braking limit along a trajectory (PX4 MPC_ACC_HOR_MAX is 5)")
    max_lateral_accel_m_s2: float = opt(1.5, "turn speed cap: speed^2 / turn radius stays below this")
    max_yaw_rate_deg_s: float = opt(
        40.0, "yaw setpoint rate limit, below PX4's MPC_YAWRAUTO_MAX (45): the pilot knows where the camera looks"
    )
    blind_speed_m_s: float = opt(0.5, "speed while the way ahead is 70 deg or more off the camera's heading")
    setpoint_hz: float = opt(20.0, "offboard setpoint rate; PX4 needs > 2 Hz, MAVSDK streams 20 Hz")
    plan_timeout_s: float = opt(1.0, "no fresh valid plan for this long -> hold while still streaming")
    link_hold_s: float = opt(0.3, "ground station heartbeat (10 Hz) silent this long -> stop following plans and hold")
    link_lost_s: float = opt(3.0, "ground station silent this long -> link-lost action")
    link_lost_action: str = opt("hold", "'hold' or 'land' when the ground station link is lost")
    drone_radius_m: float = opt(
        0.25,
        "obstacle inflation when checking a trajectory: a 0.15 m airframe plus 0.1 m for tracking lag and map error",
    )
    airframe_radius_m: float = opt(
        0.15,
        "the airframe's own radius: the drone slows to stop before its body would sweep a cell not seen free "
        "(unknown space may hide a pole the camera never faced); 0 = only the path's centre line",
    )
    geofence_radius_m: float = opt(50.0, "trajectories leaving this radius around home are refused")
    max_plan_age_s: float = opt(1.0, "plans made from older maps are refused")
    mavsdk_url: str = opt("udpin://127.0.0.1:14540", "MAVSDK connection url to the flight controller")


@dataclass
class VioConfig:
    forward_hz: float = opt(
        30.0, "VIO poses forwarded to the flight controller (ODOMETRY) at most this often; PX4 wants 30-50"
    )
    min_rate_hz: float = opt(20.0, "VIO arriving slower than this fails the rate check (status, preflight)")
    max_age_s: float = opt(0.2, "a VIO pose older than this is never forwarded: the stream stops, it does not freeze")
    max_jump_m: float = opt(0.5, "a VIO step larger than this plus max_speed_m_s * dt is a jump: forwarding stops")
    max_speed_m_s: float = opt(5.0, "fastest the drone can move (for the jump check)")
    recover_samples: int = opt(
        15, "after a jump, this many consistent poses resume forwarding with a new reset counter"
    )
    position_std_m: float = opt(
        0.05, "position standard deviation sent with each pose (EKF2 uses max(it, EKF2_EVP_NOISE))"
    )
    angle_std_rad: float = opt(0.05, "attitude standard deviation sent with each pose")
    velocity_std_m_s: float = opt(0.1, "velocity standard deviation sent with each pose")


@dataclass
class PreflightConfig:
    required: bool = opt(True, "the pilot refuses to take off unless the preflight checks pass")
    camera_min_fps: float = opt(10.0, "depth frames arriving slower than this fail the camera check")
    pose_max_age_s: float = opt(0.3, "a newest pose older than this fails the pose check")
    pose_max_diff_m: float = opt(0.3, "VIO and flight-controller positions further apart than this fail")
    link_max_latency_ms: float = opt(
        100.0,
        "ground-station heartbeats: a median one-way latency (arrival - stamp) over the wait above this fails; a "
        "beat sent in the wait counts when it arrives within this of the wait's end",
    )
    battery_min_v: float = opt(14.0, "battery below this voltage fails (4S LiPo: 3.5 V per cell)")
    wait_s: float = opt(3.0, "how long the checks collect data before judging")


WAYPOINT_MODES = ("tsnet", "checked", "geodesic")  # planner.waypoints: see groundstation.flight.planner.Planner
SMOOTHING_MODES = ("spline", "batched")  # planner.smoothing: see groundstation.flight.waypoints.geodesic_waypoints
PLANNER_BACKENDS = ("auto", "openvino", "torch")  # planner.backend: see groundstation.models.runtime
PLANNER_PRECISIONS = ("int8", "fp32")  # planner.precision: see groundstation.models.runtime
TRAIN_DEVICES = ("cpu", "cuda", "auto")  # train.device: see groundstation.training.train.resolve_device
TSNET_TARGETS = ("labeller", "geodesic")  # train.tsnet_targets: see groundstation.training.train.tsnet_inputs
TRANSPORT_MODES = ("auto", "peer", "client")  # transport.mode: see common.transport
TRANSPORT_SECURITY = ("auto", "mtls", "none")  # transport.security: see common.transport


@dataclass
class PlannerConfig:
    weights: str = opt("", "TPNet+TSNet checkpoint; empty = the shipped weights")
    device: str = opt("cpu", "torch device for inference ('cuda' needs backend torch or auto)")
    backend: str = opt(
        "auto",
        "'openvino' (exported copies of the checkpoints, cached beside them; faster on a CPU), 'torch' (the "
        "reference; CUDA) or 'auto' (openvino on the CPU, torch otherwise)",
    )
    precision: str = opt(
        "int8",
        "TPNet in the OpenVINO backend with geodesic waypoints: 'int8' (NNCF post-training quantisation, "
        "calibrated on validation scenes, held-out coverage within 0.01 of fp32; exported once and cached) or "
        "'fp32'. Backend torch and the other waypoint modes run fp32",
    )
    threads: int = opt(
        0,
        "inference intra-op threads (OpenVINO's, unpinned); 0 = auto: every core while the 1-minute load leaves "
        "them idle, else 1 (threads on busy cores wait on each other). Backend torch: torch's threads, 0 = 1. "
        "Where it allows two cores (auto while idle, or >= 2), geodesic waypoints' grid work also starts on a "
        "second thread beside the networks (the same waypoints, ~0.6x the time on two idle cores)",
    )
    waypoints: str = opt(
        "geodesic",
        "'geodesic' (a shortest path inside each proposal: collision-free by construction, the best held-out "
        "coverage), 'checked' (TSNet's; those within the drone radius of an obstacle replaced by 'geodesic'; "
        "cheaper, less coverage) or 'tsnet' (the paper's network alone; cuts corners)",
    )
    smoothing: str = opt(
        "spline",
        "geodesic waypoints' smoothing: 'spline' (scipy's smoothing spline per path, as the labellers') or "
        "'batched' (least-squares B-splines of every head in one compiled call: the same held-out quality, less "
        "time per head, but flights through real-map worlds wandered with it: docs/experiments/plan-speed.md)",
    )
    policy: str = opt("explore", "'explore' (prefer unknown, avoid track) or 'route' (follow operator route)")
    stale_map_s: float = opt(0.5, "maps older than this on arrival are dropped and counted")


@dataclass
class TrainConfig:
    data: str = opt(
        "data/train", "dataset root from `forkpath datagen` (its datagen.out default); several: comma-separated"
    )
    out: str = opt("runs/train", "run directory: last.pt (resumable), best.pt (weights only), metrics.jsonl")
    seed: int = opt(0, "seeds torch, the data order and the goal draws")
    epochs: int = opt(40, "upper bound on epochs; time_budget_s usually ends a CPU run first")
    max_steps: int = opt(0, "stop after this many optimizer steps (0 = none): equal-step ablations")
    time_budget_s: float = opt(
        0.0, "stop after this wall time (0 = none); the lr schedule follows whichever ends first"
    )
    max_train_samples: int = opt(0, "use at most this many training samples (0 = all)")
    max_val_samples: int = opt(256, "validate on at most this many samples (0 = all)")
    batch_size: int = opt(16, "samples per step (per process under torchrun)")
    optimizer: str = opt("adamw", "'adamw' (default: converges in a CPU budget) or 'sgd' (the paper, momentum)")
    lr: float = opt(2e-3, "peak learning rate (use ~0.05 with sgd)")
    momentum: float = opt(0.9, "SGD momentum")
    weight_decay: float = opt(1e-4, "L2 / decoupled weight decay")
    lr_decay: str = opt("cosine", "'cosine' (to 2 % of lr) or 'step' (x0.1 at 60 % and 85 %, as the paper's decay)")
    warmup_steps: int = opt(50, "linear warm-up steps")
    threads: int = opt(0, "torch intra-op threads; 0 = torch's default")
    device: str = opt(
        "cpu",
        "'cpu', 'cuda' (under torchrun each process takes GPU LOCAL_RANK, DDP over nccl) or 'auto' (cuda if "
        "torch sees one)",
    )
    checkpoint_every_s: float = opt(60.0, "write last.pt at least this often (and at every epoch end)")
    flip: bool = opt(True, "left-right mirror augmentation (the ego frame is symmetric)")
    k: int = opt(4, "TPNet proposals (the paper's k)")
    widths: list[int] = opt(
        [12, 24, 48],
        "TPNet channels at 1/2, 1/4, 1/8 resolution (the shipped TPNet: [24, 48, 96], widened from a default run)",
    )
    skips: bool = opt(True, "TPNet skip connections (ablation: false)")
    dilation: int = opt(2, "TPNet base dilation (ablation: 1 = no dilation)")
    deep_supervision: bool = opt(True, "TPNet auxiliary head after the last decoder layer (ablation: false)")
    end_head: bool = opt(
        False, "TPNet end map per proposal (where its way leaves the window; read by the geodesic waypoints)"
    )
    end_weight: float = opt(0.02, "weight of the end maps' cross entropy")
    freeze_trunk: bool = opt(
        False, "train only TPNet's end head, on a frozen train.init_from (its proposals stay as they were)"
    )
    pos_weight: float = opt(10.0, "cross-entropy weight of path cells (paths cover ~2 % of the grid)")
    path_radius_cells: int = opt(2, "ground-truth paths are widened by this many cells before the loss")
    obstacle_lambda: float = opt(1.0, "weight of the obstacle loss (the paper's lambda)")
    conf_weight: float = opt(0.1, "weight of the confidence head's BCE")
    mcl: str = opt("assign", "'assign': every ground truth to its own head (Hungarian); 'random': the paper's one draw")
    wta_eps_start: float = opt(0.5, "relaxed-WTA share of the losers at the start (fights dead heads)")
    wta_eps_end: float = opt(0.05, "relaxed-WTA share of the losers after 70 % of training")
    init_from: str = opt(
        "",
        "start from this checkpoint's weights (same model config, or a TPNet of narrower widths that divide "
        "train.widths: widened), e.g. to fine-tune",
    )
    tsnet_tpnet: str = opt("", "TPNet checkpoint: train TSNet on its proposals too (empty = ground-truth masks only)")
    tsnet_tpnet_share: float = opt(0.5, "share of TSNet inputs taken from TPNet proposals when tsnet_tpnet is set")
    tsnet_targets: str = opt(
        "labeller",
        "TSNet's target on TPNet proposals: 'labeller' (the ground-truth path of the best-matching head) or "
        "'geodesic' (the paper's: the planned path to where a random head's proposal leaves the map)",
    )


@dataclass
class SimConfig:
    world: str = opt(
        "maze",
        "world kind (corridor_L, corridor_T, corridor_X, rooms, hall_pillars, clutter, dead_end, maze) or a "
        ".yaml/.json/.pgm file (a .yaml may be a ROS map_server map: its image extruded into walls)",
    )
    world_seed: int = opt(0, "seed of a generated world (same seed, same world)")
    pgm_resolution_m: float = opt(0.05, "cell size of a .pgm world")
    route: list[str] = opt([], "forced junction choices for generated worlds, e.g. ['left', 'straight']")
    speed_m_s: float = opt(0.8, "scripted path: flying speed along the world's centre-line")
    vio_hz: float = opt(100.0, "VIO pose rate (30-200 Hz)")
    vio_noise_m: float = opt(0.005, "VIO white position noise sigma per sample")
    vio_noise_rad: float = opt(0.002, "VIO white attitude noise sigma per sample")
    vio_drift_m_per_sqrt_s: float = opt(0.01, "VIO position random-walk drift")
    vio_drift_rad_per_sqrt_s: float = opt(0.002, "VIO yaw random-walk drift")
    seed: int = opt(0, "seed of the camera noise and VIO noise")
    render_threads: int = opt(1, "ray-casting threads (0 = all cores)")


@dataclass
class DatagenConfig:
    out: str = opt("data/train", "dataset directory (shards + manifest.json)")
    scenes: int = opt(3000, "samples to generate")
    seed: int = opt(0, "master seed: same seed and config, same samples")
    labeller: str = opt("geodesic", "'geodesic' (exact, fast) or 'rrtstar' (OMPL, the paper's labeller)")
    source: str = opt("mixed", "'sim' worlds, 'pgm' real floor plans, or 'mixed' (every pgm_every-th shard from pgm)")
    pgm_every: int = opt(4, "in 'mixed', one shard in this many comes from the real floor plans")
    sensor: str = opt("camera", "'camera' (sim depth camera + onboard mapper) or 'visibility' (2D rays, faster)")
    fov_deg: float = opt(87.0, "horizontal field of view of the 'visibility' sensor (D435)")
    shard_size: int = opt(64, "samples per shard file (one world per shard)")
    g_max: int = opt(
        4, "goal slots per sample: the k = 4 largest ways to go (more cannot all be covered by k proposals)"
    )
    n_waypoints: int = opt(16, "T: waypoints per TSNet target")
    clearance_cells: float = opt(
        5.0, "paths keep this many cells from occupied cells (0.25 m: more than the 0.2 m drone radius the eval checks)"
    )
    scene_spacing_m: float = opt(0.5, "flight distance between two scenes of one flight")
    warmup_m: float = opt(1.0, "flight distance before the first scene (builds map and track)")
    rrt_planner: str = opt("rrtstar", "OMPL planner of the 'rrtstar' labeller: rrtstar, informed, bitstar")
    rrt_time_s: float = opt(1.0, "OMPL time per goal for the 'rrtstar' labeller")


@dataclass
class Config:
    transport: TransportConfig = dataclasses.field(default_factory=TransportConfig)
    map: MapConfig = dataclasses.field(default_factory=MapConfig)
    camera: CameraConfig = dataclasses.field(default_factory=CameraConfig)
    autopilot: AutopilotConfig = dataclasses.field(default_factory=AutopilotConfig)
    pilot: PilotConfig = dataclasses.field(default_factory=PilotConfig)
    vio: VioConfig = dataclasses.field(default_factory=VioConfig)
    preflight: PreflightConfig = dataclasses.field(default_factory=PreflightConfig)
    planner: PlannerConfig = dataclasses.field(default_factory=PlannerConfig)
    sim: SimConfig = dataclasses.field(default_factory=SimConfig)
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)
    datagen: DatagenConfig = dataclasses.field(default_factory=DatagenConfig)


T = TypeVar("T")


def _coerce(value: Any, annotation: Any, key: str) -> Any:
    """Check `value` against a field annotation; ints are accepted for floats."""
    origin = typing.get_origin(annotation)
    if origin is list:
        (item_type,) = typing.get_args(annotation)
        if not isinstance(value, list):
            raise ConfigError(f"{key}: expected a list, got {type(value).__name__} {value!r}")
        return [_coerce(v, item_type, f"{key}[{i}]") for i, v in enumerate(value)]
    if origin in (typing.Union, types.UnionType):
        for arg in typing.get_args(annotation):
            try:
                return _coerce(value, arg, key)
            except ConfigError:
                continue
        raise ConfigError(f"{key}: {value!r} does not match {annotation}")
    if annotation is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if annotation is type(None):
        if value is None:
            return None
        raise ConfigError(f"{key}: expected none")
    if not isinstance(value, annotation) or (annotation is int and isinstance(value, bool)):
        raise ConfigError(f"{key}: expected {annotation.__name__}, got {type(value).__name__} {value!r}")
    return value


def _apply(section: Any, values: dict[str, Any], prefix: str) -> None:
    hints = typing.get_type_hints(type(section))
    names = {f.name for f in dataclasses.fields(section)}
    for key, value in values.items():
        if key not in names:
            raise ConfigError(f"unknown key '{prefix}{key}' (known: {', '.join(sorted(names))})")
        setattr(section, key, _coerce(value, hints[key], prefix + key))


def _parse_override(text: str) -> tuple[str, str, Any]:
    if "=" not in text or "." not in text.split("=", 1)[0]:
        raise ConfigError(f"override '{text}' is not of the form section.key=value")
    dotted, raw = text.split("=", 1)
    section, key = dotted.strip().split(".", 1)
    try:  # TOML literal first (numbers, bools, lists, quoted strings), bare string otherwise
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return section, key, value


def load_config(path: str | Path | None = None, overrides: list[str] | None = None, base: T | None = None) -> T:
    """Build a config: defaults (or `base`), then the TOML file at `path`, then `section.key=value` overrides."""
    cfg: Any = base if base is not None else Config()
    data: dict[str, Any] = {}
    if path:
        try:
            data = tomllib.loads(Path(path).read_text())
        except FileNotFoundError as exc:
            raise ConfigError(f"config file not found: {path}") from exc
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise ConfigError(f"config file {path} is not valid TOML: {exc}") from exc
        except OSError as exc:  # a folder, no permission ...
            raise ConfigError(f"cannot read config file {path}: {exc.strerror or exc}") from None
    for text in overrides or []:
        section, key, value = _parse_override(text)
        data.setdefault(section, {})[key] = value
    sections = {f.name for f in dataclasses.fields(cfg)}
    for name, values in data.items():
        if name not in sections:
            raise ConfigError(f"unknown config section '{name}' (known: {', '.join(sorted(sections))})")
        if not isinstance(values, dict):
            raise ConfigError(f"config section '{name}' must be a table")
        _apply(getattr(cfg, name), values, f"{name}.")
    if isinstance(cfg, Config):
        check_values(cfg)
    return typing.cast(T, cfg)


CHOICES: dict[tuple[str, str], tuple[str, ...]] = {
    ("planner", "waypoints"): WAYPOINT_MODES,
    ("planner", "smoothing"): SMOOTHING_MODES,
    ("planner", "backend"): PLANNER_BACKENDS,
    ("planner", "precision"): PLANNER_PRECISIONS,
    ("planner", "policy"): ("explore", "route"),
    ("train", "tsnet_targets"): TSNET_TARGETS,
    ("train", "device"): TRAIN_DEVICES,
    ("train", "optimizer"): ("adamw", "sgd"),
    ("train", "lr_decay"): ("cosine", "step"),
    ("train", "mcl"): ("assign", "random"),
    ("transport", "mode"): TRANSPORT_MODES,
    ("transport", "security"): TRANSPORT_SECURITY,
    ("pilot", "link_lost_action"): ("hold", "land"),
    ("camera", "preset"): ("d435", "d415"),
    ("datagen", "labeller"): ("geodesic", "rrtstar"),
    ("datagen", "source"): ("sim", "pgm", "mixed"),
    ("datagen", "sensor"): ("camera", "visibility"),
    ("datagen", "rrt_planner"): ("rrtstar", "informed_rrtstar", "bitstar"),
}

# Numeric ranges, checked once at load. Every number must be finite; unless listed here it must be >= 0, and one
# named in a rate (`*_hz`) must be > 0. (lo, hi) are inclusive; None leaves that side open.
RANGES: dict[tuple[str, str], tuple[float | None, float | None]] = {
    ("map", "rows"): (8, 1024),
    ("map", "cols"): (8, 1024),
    ("map", "resolution_m"): (0.005, 1.0),
    ("map", "flight_height_m"): (0.1, 50.0),
    ("map", "height_band_m"): (0.01, 5.0),
    ("map", "world_size_m"): (1.0, 2000.0),
    ("map", "p_hit"): (0.5, 1.0),
    ("map", "p_miss"): (0.0, 0.5),
    ("map", "p_min"): (0.0, 0.5),
    ("map", "p_max"): (0.5, 1.0),
    ("map", "p_occupied"): (0.01, 0.99),
    ("map", "camera_clock_offset_s"): (-10.0, 10.0),
    ("map", "pose_extrapolate_s"): (0.0, 0.1),
    ("map", "pixel_stride"): (1, 64),
    ("map", "min_valid_fraction"): (0.0, 1.0),
    ("map", "pose_max_speed_m_s"): (0.1, 100.0),
    ("camera", "width_px"): (16, 4096),
    ("camera", "height_px"): (16, 4096),
    ("camera", "fps"): (1, 300),
    ("camera", "depth_scale_m"): (1e-6, 1.0),
    ("camera", "pitch_rad"): (-1.6, 1.6),
    ("camera", "hfov_deg"): (0.0, 179.0),
    ("camera", "edge_dropout"): (0.0, 1.0),
    ("camera", "random_dropout"): (0.0, 1.0),
    ("camera", "grazing_max_deg"): (0.0, 90.0),
    ("autopilot", "onboard_port"): (1, 65535),
    ("autopilot", "gcs_port"): (0, 65535),
    ("autopilot", "local_port"): (0, 65535),
    ("autopilot", "gcs_local_port"): (0, 65535),
    ("autopilot", "home_lat_deg"): (-90.0, 90.0),
    ("autopilot", "home_lon_deg"): (-180.0, 180.0),
    ("autopilot", "home_alt_m"): (-500.0, 9000.0),
    ("pilot", "max_speed_m_s"): (0.05, 20.0),
    ("pilot", "max_accel_m_s2"): (0.05, 20.0),
    ("pilot", "setpoint_hz"): (2.0, 200.0),
    ("pilot", "drone_radius_m"): (0.01, 5.0),
    ("pilot", "airframe_radius_m"): (0.0, 5.0),
    ("pilot", "geofence_radius_m"): (0.5, 5000.0),
    # the pilot keeps the newest 10 s of heartbeats (onboard/flight.py): the wait and the late beats after it fit
    ("preflight", "wait_s"): (0.5, 8.0),
    ("preflight", "link_max_latency_ms"): (0.0, 2000.0),
    ("vio", "forward_hz"): (1.0, 1000.0),
    ("vio", "recover_samples"): (1, 10_000),
    ("sim", "vio_hz"): (1.0, 1000.0),
    ("sim", "pgm_resolution_m"): (0.005, 1.0),
    ("train", "epochs"): (1, 100_000),
    ("train", "batch_size"): (1, 65_536),
    ("train", "k"): (1, 32),
    ("train", "dilation"): (1, 16),
    ("train", "lr"): (1e-9, 10.0),
    ("train", "momentum"): (0.0, 1.0),
    ("train", "tsnet_tpnet_share"): (0.0, 1.0),
    ("train", "wta_eps_start"): (0.0, 1.0),
    ("train", "wta_eps_end"): (0.0, 1.0),
    ("datagen", "scenes"): (1, 10_000_000),
    ("datagen", "shard_size"): (1, 100_000),
    ("datagen", "g_max"): (1, 32),
    ("datagen", "n_waypoints"): (2, 256),
    ("datagen", "pgm_every"): (1, 1000),
    ("datagen", "fov_deg"): (1.0, 360.0),
}


def value_range(section: str, key: str) -> tuple[float | None, float | None]:
    """The inclusive range of a numeric field: its RANGES entry, else > 0 for a rate, else >= 0."""
    return RANGES.get((section, key), (1e-12 if key.endswith("_hz") else 0.0, None))


def check_values(cfg: Any) -> None:
    """Every field against its choices or range (see CHOICES and RANGES); raises ConfigError naming the key."""
    for section in dataclasses.fields(cfg):
        obj = getattr(cfg, section.name)
        for f in dataclasses.fields(obj):
            key = (section.name, f.name)
            value = getattr(obj, f.name)
            name = f"{section.name}.{f.name}"
            if key in CHOICES:
                if value not in CHOICES[key]:
                    raise ConfigError(f"{name}: {value!r} is not one of {', '.join(CHOICES[key])}")
                continue
            if isinstance(value, bool) or not isinstance(value, int | float):
                continue
            if not math.isfinite(value):
                raise ConfigError(f"{name}: {value!r} is not a finite number")
            lo, hi = value_range(section.name, f.name)
            if (lo is not None and value < lo) or (hi is not None and value > hi):
                raise ConfigError(
                    f"{name}: {value!r} is outside [{lo if lo is not None else '-inf'}, "
                    f"{hi if hi is not None else 'inf'}]"
                )


def dump_config(cfg: Any) -> str:
    """Effective config as TOML text, each key with its reason as a comment."""
    lines: list[str] = []
    for section in dataclasses.fields(cfg):
        obj = getattr(cfg, section.name)
        lines.append(f"[{section.name}]")
        for f in dataclasses.fields(obj):
            lines.append(f"{f.name} = {_toml_value(getattr(obj, f.name))}  # {f.metadata.get('why', '')}")
        lines.append("")
    return "\n".join(lines)


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return repr(value)


REFERENCE_HEADER = """# Configuration

Every node reads the same typed config (`common/config.py`): built-in defaults, then an optional TOML
file (`--config FILE.toml`), then `--set section.key=value` overrides (values are TOML literals:
`--set "transport.connect=['tcp/192.168.1.10:7447']"`). Unknown sections or keys, wrong types and values
outside a field's choices are one-line errors. `forkpath <command> --print-config` prints the effective
config as TOML, every field with its reason.

This page is generated from the defaults: `python -m common.config > docs/configuration.md`.
"""


def reference_markdown(cfg: Any | None = None) -> str:
    """Every section and key with its default, choices and reason, as the markdown of docs/configuration.md."""
    cfg = Config() if cfg is None else cfg
    lines = [REFERENCE_HEADER]
    for section in dataclasses.fields(cfg):
        lines += [f"## [{section.name}]", "", "| key | default | allowed | meaning |", "|---|---|---|---|"]
        for f in dataclasses.fields(getattr(cfg, section.name)):
            why = f.metadata.get("why", "").replace("|", "\\|")
            value = getattr(getattr(cfg, section.name), f.name)
            choices = CHOICES.get((section.name, f.name))
            allowed = ""
            if choices:
                allowed = ", ".join(f"`{c}`" for c in choices)
            elif isinstance(value, int | float) and not isinstance(value, bool):
                lo, hi = value_range(section.name, f.name)
                lo_text = "> 0" if lo == 1e-12 else f">= {lo:g}" if lo is not None else ""
                allowed = f"{lo_text} .. {hi:g}" if hi is not None and lo_text else lo_text or f"<= {hi:g}"
            default = _toml_value(value).replace("|", "\\|")
            lines.append(f"| `{f.name}` | `{default}` | {allowed} | {why} |")
        lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    print(reference_markdown(), end="")
