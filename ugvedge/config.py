"""The one settings model: every default of DESIGN.md lives here once.

Precedence (highest first): explicit overrides (CLI flags, ``--set a.b=c``), ``UGVEDGE_*``
environment variables (nested with ``__``, e.g. ``UGVEDGE_CHANNEL__MODE=rayleigh``), a TOML or
YAML file (``--config PATH`` or ``UGVEDGE_CONFIG``), then the defaults below.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, Field, model_validator
from pydantic_settings import (
    BaseSettings,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
    TomlConfigSettingsSource,
    YamlConfigSettingsSource,
)

ROLES: tuple[str, str] = ("front", "rear")


class LidarPreset(BaseModel):
    """A ring LiDAR resolution: ``channels`` elevation rings x ``columns`` azimuth steps."""

    channels: int = Field(gt=0)
    columns: int = Field(gt=0)

    @property
    def rays(self) -> int:
        return self.channels * self.columns


class SimSettings(BaseModel):
    """Physics, time, robots, cargo and LiDAR (DESIGN.md sections 3 and 4)."""

    slot_s: float = Field(0.1, gt=0, description="control slot length (10 Hz)")
    physics_hz: int = Field(240, gt=0, description="PyBullet fixed time step rate")
    max_slots: int = Field(600, gt=0, description="episode limit in slots (60 s)")
    # Robot (Jackal-class) hardware limits and the safer commanded limits we use.
    hw_v_max_mps: float = 2.0
    hw_w_max_radps: float = 2.0
    v_front_mps: float = Field(0.5, description="constant forward speed of the front UGV")
    front_ramp_slots: int = Field(
        20,
        ge=0,
        description="soft start: the front's speed ramps to v_front over this many slots"
        " (0 = none), so the rear's first command, up to T_up late, lands before the gap opens",
    )
    v_max_mps: float = Field(1.0, gt=0, description="commanded linear speed limit")
    rear_dv_max_mps: float = Field(
        0.5, gt=0, description="pi2's linear action: +- this around the front's commanded speed"
    )
    w_max_radps: float = Field(1.0, gt=0, description="commanded angular speed limit")
    goal_distance_scale_m: float = Field(
        20.0, gt=0, description="observation: goal distance / this, clipped to [0, 1]"
    )
    hinge_limit_deg: float = 30.0
    box_size_m: tuple[float, float, float] = (0.60, 0.40, 0.30)
    box_mass_kg: float = 4.0
    # Drive model (simulator/robot.py): current-limited DC-motor force per side + tyre grip
    drive_gain_n_per_mps: float = Field(425.0, gt=0, description="force per m/s speed error")
    drive_yaw_gain_nm_per_radps: float = Field(60.0, gt=0, description="yaw torque per rad/s")
    drive_force_max_n: float = Field(80.0, gt=0, description="traction limit, both sides")
    track_width_m: float = 0.37
    accel_max_mps2: float = Field(1.0, gt=0, description="motor driver setpoint ramp")
    yaw_accel_max_radps2: float = Field(4.0, gt=0, description="motor driver setpoint ramp")
    lateral_grip_mu: float = Field(0.6, gt=0, description="tyre lateral friction coefficient")
    plate_friction: float = Field(0.7, gt=0, description="rubber pad on cardboard (x box's 1.0)")
    box_friction: float = 1.0
    floor_friction: float = 0.5
    hinge_damping_nms: float = Field(1.0, ge=0, description="passive plate hinge damping")
    clamp_preload_mps: float = Field(0.2, ge=0, description="rear push margin (reset, expert)")
    solver_iterations: int = Field(50, gt=0)
    # Route of the front UGV's navigation stack (simulator/route.py): goal vector and expert
    route_fillet_radius_m: float = Field(1.6, gt=0, description="corner fillet radius")
    route_extend_past_zone_m: float = Field(4.0, ge=0, description="path runs on past the zone")
    route_step_m: float = Field(0.05, gt=0, description="path resolution")
    route_lookahead_m: float = Field(
        1.0, gt=0, description="goal vector: carrot distance ahead on the route"
    )
    # Warehouse layout (simulator/layout.py)
    zone_size_m: float = Field(1.2, gt=0, description="square loading zone side")
    route_length_m: tuple[float, float] = (8.0, 20.0)
    # LiDAR
    lidar_preset: str = "paper"
    lidar_presets: dict[str, LidarPreset] = Field(
        default_factory=lambda: {
            "paper": LidarPreset(channels=16, columns=1250),  # 20,000 rays, the paper's scale
            "medium": LidarPreset(channels=16, columns=512),  # 8,192 rays
            "light": LidarPreset(channels=16, columns=256),  # 4,096 rays
            "tiny": LidarPreset(channels=8, columns=128),  # 1,024 rays, tests only
        }
    )
    lidar_vfov_deg: float = Field(15.0, description="elevation spans +-this angle")
    lidar_min_range_m: float = 0.3
    lidar_max_range_m: float = 30.0
    lidar_threads: int = Field(0, description="rayTestBatch numThreads; 0 = all cores")
    lidar_backend: Literal["pybullet", "embree"] = Field(
        "pybullet",
        description="ray caster of WarehouseWorld.scan. pybullet (rayTestBatch) is the default"
        " because it is the reference; embree (embreex, simulator/embree_lidar.py, ~8x faster at"
        " the light preset, ~14x at paper) traces the same rays against a triangle copy of the"
        " world and is eligible once its agreement check against rayTestBatch passes"
        " (tests/simulator/test_embree_lidar.py; figures in docs/SIMULATOR.md)",
    )
    shm_key_base: int = Field(12347, description="PyBullet shared-memory key of pair 0")

    @property
    def physics_steps_per_slot(self) -> int:
        return round(self.slot_s * self.physics_hz)

    def preset(self, name: str | None = None) -> LidarPreset:
        key = name or self.lidar_preset
        if key not in self.lidar_presets:
            raise ValueError(f"unknown LiDAR preset {key!r}; known: {sorted(self.lidar_presets)}")
        return self.lidar_presets[key]


class SeedSettings(BaseModel):
    """Disjoint seed ranges [start, stop) for training, validation and evaluation."""

    train: tuple[int, int] = (0, 100_000)
    validation: tuple[int, int] = (100_000, 101_000)
    evaluation: tuple[int, int] = (200_000, 201_000)

    @model_validator(mode="after")
    def _disjoint(self) -> SeedSettings:
        spans = sorted([self.train, self.validation, self.evaluation])
        for (a0, a1), (b0, _b1) in zip(spans, spans[1:], strict=False):
            if a0 >= a1 or a1 > b0:
                raise ValueError(f"seed ranges must be non-empty and disjoint: {spans}")
        return self

    def range(self, split: Literal["train", "validation", "evaluation"]) -> range:
        lo, hi = getattr(self, split)
        return range(lo, hi)


class ChannelSettings(BaseModel):
    """Uplink model r = B log2(1 + p g / N0), T_up = bits / r, and the gain g(t) it runs on
    (DESIGN.md section 6; the modes and the rayleigh calibration: docs/CHANNEL.md)."""

    mode: Literal["markov", "levels", "rayleigh"] = Field(
        "markov",
        description="gain model. markov (default): the paper's levels as states of a Markov "
        "channel, so g(t) predicts g(t + 1), the slot in which pi3's k (picked from g(t)) is "
        "used; levels: the paper's literal i.i.d. draw per slot, for comparison; rayleigh: path "
        "loss from the UGV's position + correlated shadowing + Rayleigh fading",
    )
    bandwidth_hz: float = Field(200e3, gt=0, description="B per UGV")
    power_w: float = Field(0.1, gt=0, description="transmit power p")
    noise_w: float = Field(1e-3, gt=0, description="noise power N0")
    levels_db: tuple[float, ...] = Field(
        (-30.0, -20.0, -10.0, 0.0, 10.0, 20.0, 30.0),
        description="the paper's gain levels (levels mode: drawn uniformly; markov mode: the "
        "chain's states, sorted); their range also normalizes g in pi3's state s3",
    )
    stay_prob: float = Field(
        0.9,
        ge=0.0,
        lt=1.0,
        description="markov mode: probability of keeping the level in a slot (else one level up "
        "or down, (1 - p) / 2 each). 0.9: mean dwell 1 / (1 - p) = 10 slots = 1 s on an inner "
        "level, so the gain pi3 sees in slot t is the gain of slot t + 1 in 9 slots of 10",
    )
    alpha: float = Field(
        3.0,
        description="rayleigh mode: path-loss exponent; 3 (DESIGN.md) is the usual indoor "
        "figure with obstructions between 2 (free space) and 4",
    )
    access_point_xy: tuple[float, float] = Field(
        (10.3, 7.8),
        description="rayleigh mode: access point (world metres). Halls span (0, 0)..(Lx, Ly) "
        "with median (Lx, Ly) = (20.6, 15.5) m over seeds 0-999 and 200000-200999 "
        "(simulator/layout.py), so (10.3, 7.8) is the centre of the typical floor, where a "
        "warehouse AP would hang",
    )
    reference_distance_m: float = Field(
        7.6,
        gt=0,
        description="rayleigh mode: d_ref, where the path-loss part is 0 dB. Calibrated so that "
        "the median gain over the floor UGVs drive on is ~0 dB, the middle of levels_db: over "
        "the routes of 1000 layouts (58,306 points) the median-0 d_ref is 7.63 m, and at 7.6 m "
        "the gain's p5/p50/p95 are -17.0/-0.05/19.5 dB, 99% inside [-30, 30] dB. Reproduce: "
        "`ugvedge channel calibrate` (docs/CHANNEL.md)",
    )
    shadowing_sigma_db: float = Field(
        6.0,
        ge=0.0,
        description="rayleigh mode: std of the log-normal shadowing in dB; 6 dB is within the "
        "3-8 dB measured indoors (factories and offices)",
    )
    shadowing_decorrelation_m: float = Field(
        5.0,
        gt=0,
        description="rayleigh mode: Gudmundson decorrelation distance d_c, correlation "
        "exp(-dd / d_c); 5 m is the scale of a shelf unit plus an aisle, the obstacles that "
        "make the shadowing",
    )
    min_distance_m: float = Field(1.0, gt=0, description="d is clipped below this (rayleigh mode)")
    loss_prob: float = Field(0.0, ge=0.0, le=1.0, description="uplink frame loss probability")
    seed: int = 0


class CodecSettings(BaseModel):
    """Latent size, k range and payload format (DESIGN.md section 5)."""

    latent_dim: int = 128
    k_min: int = 1
    k_max: int = 127
    k_initial: int = 20
    codec: Literal["lsa", "prefix"] = "lsa"
    dtype: Literal["float32", "float16"] = "float32"


class RewardSettings(BaseModel):
    """Weights of the paper's r1, r2, r3 (costs) and the misalignment threshold phi_T."""

    w1: float = 1.0
    w2: float = 0.5
    w3: float = 1.0
    w4: float = 1.0
    w5: float = 1.0
    w6: float = 0.8
    w7: float = 0.2
    phi_t_deg: float = 15.0
    spacing_scale_m: float = Field(0.1, gt=0, description="r2: spacing errors / this, clip 1")
    t_up_scale_s: float = Field(0.2, gt=0, description="r3: max(T_up) / this, clipped to 1")
    success_bonus: float = Field(10.0, ge=0, description="terminal reward on success")
    k_success_bonus: float = Field(
        0.0,
        ge=0,
        description="phase 2 (pi3): terminal reward on success; 0: nearly every episode succeeds "
        "whatever k, so a bonus is variance the critic cannot place (s3 has no goal distance)",
    )
    failure_penalty: float = Field(10.0, ge=0, description="terminal cost on any failure")


class ServiceSettings(BaseModel):
    """Ports and hosts of the processes (DESIGN.md section 10)."""

    host: str = "127.0.0.1"
    edge_port: int = 50051
    proxy_port: int = 50052
    world_port: int = 50053
    admin_port: int = 8000
    edge_host: str = "127.0.0.1"
    proxy_host: str = "127.0.0.1"
    world_host: str = "127.0.0.1"
    max_message_bytes: int = Field(
        4 * 1024 * 1024, description="gRPC send/receive limit (a 20k-point scan is 240 KB)"
    )
    world_slot_deadline_s: float = Field(
        1.0, gt=0, description="world: advance a slot this long after its first Drive"
    )
    world_status_max_wait_s: float = Field(
        30.0, gt=0, description="world: longest a Status(wait_for_slot) call blocks"
    )
    keepalive_time_s: float = Field(20.0, gt=0, description="gRPC keepalive ping interval")
    keepalive_timeout_s: float = Field(10.0, gt=0, description="gRPC keepalive ack timeout")
    proxy_metrics_port: int = Field(9102, description="proxy: Prometheus /metrics HTTP port")
    proxy_spin_s: float = Field(
        0.001, ge=0, description="proxy: end each hold by polling the loop for this long"
    )
    proxy_max_hold_s: float = Field(
        0.4,
        gt=0,
        description="proxy: a frame whose T_up exceeds this is dropped (outage). Below "
        "edge.slot_deadline_s, so every frame the proxy delivers reaches the edge before its "
        "slot's deadline and the edge and the in-process pair see the same frames (slot rule "
        "1); a command 4 slots after its scan is of no use at 10 Hz anyway",
    )
    proxy_max_queued_frames: int = Field(
        64, gt=0, description="proxy: frames held per stream before it is refused"
    )
    edge_targets: list[str] = Field(
        default_factory=list,
        description="proxy: the edge replicas (host:port each) it routes pairs over by "
        "rendezvous hashing (docs/SCALING.md); empty = the one edge at edge_host:edge_port",
    )
    edge_targets_file: Path | None = Field(
        None,
        description="proxy: a file naming the edge replicas, one host:port per line (# starts "
        "a comment); re-read when it changes (checked every proxy_health_interval_s); "
        "replaces edge_targets when set",
    )
    proxy_health_interval_s: float = Field(
        1.0,
        gt=0,
        description="proxy: probe each edge replica's gRPC health service this often (only "
        "with two or more replicas)",
    )
    proxy_health_timeout_s: float = Field(
        0.5, gt=0, description="proxy: a health probe not answered this fast has failed"
    )
    proxy_health_failures: int = Field(
        2,
        ge=1,
        description="proxy: consecutive failed probes that take a replica out of the healthy "
        "set (its pairs' streams are ended and the pairs placed on a healthy replica)",
    )
    proxy_pair_forget_s: float = Field(
        300.0,
        gt=0,
        description="proxy: a pair with no call through the proxy for this long loses its "
        "sticky replica; its next Join is placed by hashing over the healthy replicas again",
    )
    ugv_downlink_deadline_s: float = Field(
        2.0, gt=0, description="ugv: no downlink this long after a frame -> zero velocity"
    )
    ugv_backoff_initial_s: float = Field(0.2, gt=0, description="ugv: first reconnect wait")
    ugv_backoff_max_s: float = Field(5.0, gt=0, description="ugv: reconnect wait cap")
    ugv_scan_source: Literal["grpc", "shm"] = Field(
        "grpc", description="ugv: World.Scan over gRPC, or own rays via PyBullet shared memory"
    )
    tls_cert_file: Path | None = Field(
        None,
        description="PEM certificate (chain) the gRPC servers (edge, proxy) present; with "
        "tls_key_file it turns TLS on for them. None = plaintext gRPC (the default)",
    )
    tls_key_file: Path | None = Field(None, description="PEM private key of tls_cert_file")
    tls_ca_file: Path | None = Field(
        None,
        description="PEM CA bundle gRPC clients (UGVs, the proxy's upstream, health probes) "
        "verify the server against; set = clients connect with TLS. None = plaintext",
    )
    tls_server_name: str | None = Field(
        None,
        description="name the clients check the server certificate for, if it is not the "
        "target host (gRPC ssl_target_name_override)",
    )

    @model_validator(mode="after")
    def _tls_pair(self) -> ServiceSettings:
        if (self.tls_cert_file is None) != (self.tls_key_file is None):
            raise ValueError("service.tls_cert_file and service.tls_key_file go together")
        return self

    @model_validator(mode="after")
    def _probe_fits_interval(self) -> ServiceSettings:
        # probes start every interval; one that may outlast it would make the failover bound
        # (docs/SCALING.md) depend on the timeout instead
        if self.proxy_health_timeout_s > self.proxy_health_interval_s:
            raise ValueError(
                "service.proxy_health_timeout_s must not exceed service.proxy_health_interval_s"
            )
        return self


class EdgeSettings(BaseModel):
    """Edge server behaviour (DESIGN.md section 7)."""

    slot_deadline_s: float = Field(0.5, gt=0, description="process a half-filled slot after this")
    batch_window_ms: float = Field(2.0, ge=0, description="micro-batching window for inference")
    default_strategy: str = "drl"
    greedy_threshold_db: float = Field(0.0, description="greedy: full k above, k_min below")
    admin_token: str | None = Field(
        None,
        description="bearer token for admin mutations; None: generated at first start, stored "
        "in <db_path>.admin_token (mode 600) and printed once",
    )
    admin_https: bool = Field(
        False,
        description="serve the admin API over HTTPS with service.tls_cert_file/tls_key_file",
    )
    ugv_lost_abort_s: float = Field(
        10.0,
        gt=0,
        description="a UGV whose Control stream is gone this long mid-episode: the episode is "
        "stored as aborted (its partner is told to stop at once)",
    )
    torch_threads: int = 1
    gc_freeze: bool = Field(
        False,
        description="`ugvedge edge`: freeze the startup heap out of the garbage collector once "
        "serving (ugvedge/gc_tuning.py: full collections of it stall every slot)",
    )
    batched: bool = Field(True, description="one forward per policy per batch (False: per slot)")
    max_batch: int = Field(1024, gt=0, description="most slots in one inference batch")
    strategy_seed: int = Field(0, description="seed of the `random` k strategy")
    policy_artifacts: dict[str, str] = Field(
        default_factory=lambda: {"pi1": "pi1", "pi2": "pi2", "pi3": "pi3"},
        description="artifact names of the served PPO policies in models/manifest.json",
    )
    codec_artifact: str = Field(
        "codec_{codec}_{role}", description="artifact name of a role's codec basis (template)"
    )
    stats_bucket_s: float = Field(60.0, gt=0, description="time bucket of stored slot stats")
    store_flush_s: float = Field(2.0, gt=0, description="store writer flush interval")
    shutdown_grace_s: float = Field(2.0, ge=0, description="drain time on graceful shutdown")
    latency_samples: int = Field(200_000, gt=0, description="slot latencies kept for /v1/latency")
    max_pending_downlinks: int = Field(64, gt=0, description="per stream, before it is dropped")


class SetAbstractionSpec(BaseModel):
    """One PointNet++ set-abstraction layer: FPS to ``npoint`` centres, ball of ``radius_m``."""

    npoint: int = Field(gt=0)
    radius_m: float = Field(gt=0)
    nsample: int = Field(gt=0)
    mlp: tuple[int, ...] = Field(min_length=1)


class EncoderSettings(BaseModel):
    """On-board PointNet++ encoder (DESIGN.md section 5): scan preprocessing and architecture.

    Preprocessing is deterministic and independent of point order (ugv_client/scan_preprocess.py).
    The architecture fields are the defaults of a *new* network; a trained checkpoint carries its
    own copy of both and is loaded with those.
    """

    range_min_m: float = Field(0.3, ge=0, description="crop: drop points nearer than this")
    range_max_m: float = Field(20.0, gt=0, description="crop: drop points farther than this")
    z_min_m: float | None = Field(None, description="crop: drop points below (robot frame)")
    z_max_m: float | None = Field(None, description="crop: drop points above (robot frame)")
    voxel_size_m: float = Field(0.15, ge=0.001, description="voxel-centroid grid edge")
    max_points: int = Field(4096, gt=0, description="cap on voxels kept (canonical order)")
    sa_layers: tuple[SetAbstractionSpec, ...] = (
        SetAbstractionSpec(npoint=512, radius_m=0.8, nsample=32, mlp=(32, 32, 64)),
        SetAbstractionSpec(npoint=128, radius_m=2.0, nsample=32, mlp=(64, 64, 128)),
    )
    global_mlp: tuple[int, ...] = (128, 256)
    head_hidden: tuple[int, ...] = (256,)
    coord_scale_m: float = Field(10.0, gt=0, description="absolute coordinates / this")
    torch_threads: int = Field(1, gt=0, description="torch threads of the on-board encoder")
    init_seed: int = Field(0, description="weight init seed of a new (untrained) network")


class PretrainSettings(BaseModel):
    """Encoder pre-training (`ugvedge train encoder`, `ugvedge train codec`): data and schedule."""

    seed: int = 0
    train_episodes: int = Field(220, gt=0, description="noisy expert rollouts, train seeds")
    val_episodes: int = Field(30, gt=0, description="noisy expert rollouts, validation seeds")
    record_every: int = Field(5, gt=0, description="keep a scan pair every this many slots")
    lidar_preset: str = Field("paper", description="LiDAR preset of the dataset scans")
    noise_max: float = Field(1.2, ge=0, description="per-episode noise scale ~ U(0, this)")
    steer_noise_radps: float = Field(0.2, ge=0, description="OU steering noise at scale 1")
    speed_noise_mps: float = Field(0.03, ge=0, description="OU rear speed noise at scale 1")
    delay_prob: float = Field(0.1, ge=0, le=1, description="chance a command is delayed")
    delay_max_s: float = Field(0.25, ge=0, description="delayed commands apply U(0.1, this) late")
    noise_warmup_slots: int = Field(10, ge=0, description="no noise while the pair starts off")
    free_cap_m: float = Field(10.0, gt=0, description="targets: free distance capped here")
    sectors: int = Field(16, gt=0, description="targets: azimuth sectors of free distance")
    epochs: int = Field(2, gt=0, description="sized for a 2-core machine shared by others")
    batch_size: int = Field(32, gt=0)
    lr: float = Field(1e-3, gt=0)
    weight_decay: float = Field(1e-5, ge=0)
    head_hidden: int = Field(128, gt=0, description="regression head width (discarded)")
    checkpoint_every_steps: int = Field(100, gt=0, description="mid-epoch checkpoints")
    torch_threads: int = Field(2, gt=0)
    compile: bool = Field(True, description="torch.compile the training step (static shapes)")
    codec_episodes: int = Field(40, gt=0, description="noisy rollouts of the LSA corpus")
    codec_seed_offset: int = Field(500, ge=0, description="corpus: validation seeds from here")
    codec_trace_episodes: int = Field(3, ge=0, description="clean rollouts in latent_traces.npz")
    trace_seed_offset: int = Field(900, ge=0, description="traces: validation seeds from here")


class Phase1Settings(BaseModel):
    """Phase 1 by DAgger (`ugvedge train phase1`, training/phase1.py): pi1 and pi2 cloned from
    the privileged expert, k varied, latency active. The command's flags are these fields."""

    seed: int = Field(0, description="episode layouts, k draws, initial weights")
    rounds: int = Field(4, gt=0, description="DAgger rounds")
    episodes: int = Field(16, gt=0, description="episodes per round (rounds 1..)")
    episodes_round0: int = Field(
        48, gt=0, description="expert-only round 0 episodes (cheap: no students to run)"
    )
    betas: tuple[float, ...] = Field(
        (1.0, 0.5, 0.25, 0.0), description="chance the expert drives, per round (the last repeats)"
    )
    epochs: int = Field(30, gt=0, description="BC epochs per round")
    batch_size: int = Field(256, gt=0, description="BC minibatch (slots)")
    lr: float = Field(1e-3, gt=0, description="BC Adam step")
    net_arch: tuple[int, ...] = Field((256, 256), description="the students' actor MLP")
    action_std: float = Field(0.05, gt=0, description="the students' Gaussian action std")
    val_episodes: int = Field(12, gt=0, description="validation episodes per round")
    lidar_preset: str = Field("light", description="LiDAR preset of the episodes")
    workers: int = Field(2, gt=0, description="rollout worker processes")


class Phase2Settings(BaseModel):
    """Phase 2 (`ugvedge train phase2`, training/phase2.py): pi3 by PPO on KSelect-v0 with pi1*,
    pi2* frozen. The command's flags are these fields."""

    seed: int = Field(0, description="environment seeds, initial weights")
    steps: int = Field(40_000, gt=0, description="PPO timesteps (slots)")
    w6: float = Field(0.8, ge=0, description="r3's box-distance weight")
    w7: float = Field(0.2, ge=0, description="r3's latency weight")
    lidar_preset: str = Field("light", description="LiDAR preset of the episodes")
    envs: int = Field(2, gt=0, description="SubprocVecEnv workers")
    n_steps: int = Field(512, ge=8, description="PPO rollout per env")
    n_epochs: int = Field(10, gt=0, description="PPO epochs per update")
    lr: float = Field(3e-4, gt=0, description="Adam step")
    # r3's latency term is paid one slot after the k that caused it; a short horizon keeps the
    # terminal +-10 and the slow box-distance term from drowning it (docs/TRAINING.md)
    gamma: float = Field(0.9, ge=0, le=1, description="discount")
    gae_lambda: float = Field(0.9, ge=0, le=1, description="GAE lambda")
    ent_coef: float = Field(0.001, ge=0, description="entropy bonus")
    head: Literal["smooth", "mlp"] = Field(
        "smooth", description="smooth: ugvedge.k_policy.SmoothKPolicy; mlp: SB3's MlpPolicy"
    )
    shaping: bool = Field(
        True, description="potential-based shaping of r3's w6 term (training/envs.py, KSelect)"
    )
    net_arch: tuple[int, ...] = Field((256, 256), description="actor and critic MLP")
    eval_every: int = Field(8192, ge=0, description="timesteps between validations (0: none)")
    eval_episodes: int = Field(6, gt=0, description="validation episodes")
    coherence_slots: int = Field(1, gt=0, description="hold g for N slots (1 = DESIGN.md)")


class Pi3CloneSettings(BaseModel):
    """pi3's warm start by behaviour cloning (`ugvedge train pi3-clone`, training/pi3_clone.py):
    a rule-based k strategy drives KSelect-v0 episodes, pi3's actor learns its k and its critic
    the shaped returns; `train phase2 --init-from` then trains it by PPO on r3. The phase-2
    fields (head, net_arch, gamma, w6, w7, LiDAR preset) come from settings.phase2."""

    rule: str = Field("budget:1:8", description="the k strategy cloned (edge strategy spec)")
    episodes: int = Field(40, gt=0, description="training-seed episodes driven by the rule")
    seed: int = Field(1, description="episode layouts (train split) and initial weights")
    holdout: float = Field(
        0.2, ge=0, lt=1, description="share of episodes kept out of the fit: figures, critic stop"
    )
    bc_epochs: int = Field(100, gt=0, description="passes of the actor's cross-entropy fit")
    critic_epochs: int = Field(
        20,
        gt=0,
        description="passes of the critic's fit (actor fixed; the held-out best is kept)",
    )
    batch_size: int = Field(256, gt=0, description="slots per gradient step")
    lr: float = Field(1e-3, gt=0, description="Adam step of both fits")


class Phase1PpoSettings(BaseModel):
    """Phase 1 by PPO (`ugvedge train phase1-ppo`, training/phase1_ppo.py): pi1 and pi2 learn
    together in the same episodes (the paper's Algorithm 1), warm-started from the DAgger
    students or from scratch. The CLI flags of that command are these fields."""

    seed: int = Field(0, description="episode layouts, k draws, action sampling, init")
    episodes: int = Field(
        250, gt=0, description="training episodes per run (the paper: 250), warm-up included"
    )
    init: Literal["dagger", "scratch"] = Field(
        "dagger",
        description="dagger: start from the registered pi1/pi2 (the DAgger students); scratch: "
        "fresh policies, no critic warm-up and no behaviour cloning (the evidence for the warm "
        "start at the same budget)",
    )
    lidar_preset: str = Field("light", description="LiDAR preset of the training episodes")
    episodes_per_update: int = Field(
        1,
        gt=0,
        description="whole episodes per PPO update; 1 = Algorithm 1's 'if episode ends: train'",
    )
    n_epochs: int = Field(10, gt=0, description="PPO epochs per update")
    batch_size: int = Field(64, gt=0, description="PPO minibatch (slots)")
    learning_rate: float = Field(
        1e-4, gt=0, description="Adam step of both agents (a fine-tune: 1/3 of SB3's default)"
    )
    gamma: float = Field(
        0.98, gt=0, le=1, description="discount; 0.98 = a ~5 s horizon at 10 Hz, episodes ~25 s"
    )
    gae_lambda: float = Field(0.95, ge=0, le=1)
    clip_range: float = Field(0.2, gt=0)
    ent_coef: float = Field(0.0, ge=0)
    vf_coef: float = Field(0.5, ge=0)
    max_grad_norm: float = Field(0.5, gt=0)
    target_kl: float | None = Field(
        0.02,
        gt=0,
        description="stop an update's epochs once the approximate KL passes 1.5 x this (keeps "
        "a warm-started actor from being thrown away by one noisy update); None = never",
    )
    net_arch: tuple[int, ...] = Field(
        (256, 256), description="scratch: actor and critic MLP (dagger: the students' own)"
    )
    scratch_action_std: float = Field(
        0.2,
        gt=0,
        description="scratch: initial Gaussian std of the [0, 1] actions (SB3's default 1.0 "
        "would put most samples on the clip bounds); dagger keeps the students' 0.05",
    )
    warm_action_std: float | None = Field(
        0.01,
        gt=0,
        description="dagger: the actions' Gaussian std to start PPO from (exploration); None "
        "keeps the students' own 0.05. 0.01 because the clamp does not survive more: with the "
        "students' means plus N(0, 0.05) noise on pi2's actions the box drops within 20-80 "
        "slots, with 0.01 on both the episodes end as the deterministic students' do",
    )
    critic_warmup_rollouts: int = Field(
        5,
        ge=0,
        description="dagger: the first this many rollouts (updates) fit only the critics, "
        "actors frozen (the students' value heads were never trained, so their advantages "
        "would be noise); scratch uses 0",
    )
    critic_warmup_epochs: int = Field(
        30, gt=0, description="epochs per critic warm-up update (value regression only)"
    )
    bc_coef: float = Field(
        1.0,
        ge=0,
        description="dagger: weight of the behaviour-cloning MSE toward the expert's labels at "
        "the first actor update, annealed linearly to 0; scratch uses 0",
    )
    bc_anneal_updates: int = Field(
        100, ge=0, description="actor updates over which the BC weight falls to 0"
    )
    checkpoint_every: int = Field(
        5, gt=0, description="episodes between checkpoints (always on an update boundary)"
    )
    val_episodes: int = Field(
        30, gt=0, description="validation: paired validation seeds per k strategy"
    )
    val_strategies: tuple[str, ...] = Field(
        ("fixed:4", "fixed:16", "fixed:64"),
        description="validation: k strategies pi1/pi2 are compared under (no pi3: it is "
        "retrained on top of them, so they must hold for small, middle and large k)",
    )
    val_workers: int = Field(2, gt=0, description="validation: evaluation worker processes")


class PathSettings(BaseModel):
    """Where artifacts, stored stats and run outputs live."""

    models_dir: Path = Path("models")
    db_path: Path = Path("ugvedge.sqlite3")
    db_url: str | None = Field(
        None,
        description="shared store of edge replicas: postgresql://user@host:port/db (password "
        "in the URL or libpq's PGPASSWORD); None = the SQLite file db_path",
    )
    runs_dir: Path = Path("runs")
    docs_dir: Path = Path("docs")


class Settings(BaseSettings):
    """Every tunable of ugvedge, grouped by the part of the system it belongs to."""

    model_config = SettingsConfigDict(
        env_prefix="UGVEDGE_",
        env_nested_delimiter="__",
        extra="forbid",
    )

    sim: SimSettings = Field(default_factory=SimSettings)
    seeds: SeedSettings = Field(default_factory=SeedSettings)
    channel: ChannelSettings = Field(default_factory=ChannelSettings)
    codec: CodecSettings = Field(default_factory=CodecSettings)
    reward: RewardSettings = Field(default_factory=RewardSettings)
    service: ServiceSettings = Field(default_factory=ServiceSettings)
    edge: EdgeSettings = Field(default_factory=EdgeSettings)
    encoder: EncoderSettings = Field(default_factory=EncoderSettings)
    pretrain: PretrainSettings = Field(default_factory=PretrainSettings)
    phase1: Phase1Settings = Field(default_factory=Phase1Settings)
    phase2: Phase2Settings = Field(default_factory=Phase2Settings)
    phase1_ppo: Phase1PpoSettings = Field(default_factory=Phase1PpoSettings)
    pi3_clone: Pi3CloneSettings = Field(default_factory=Pi3CloneSettings)
    paths: PathSettings = Field(default_factory=PathSettings)
    log_level: str = "INFO"

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        sources: list[PydanticBaseSettingsSource] = [init_settings, env_settings]
        path = _CONFIG_FILE_OVERRIDE or os.environ.get("UGVEDGE_CONFIG")
        if path:
            p = Path(path)
            if not p.is_file():
                raise FileNotFoundError(f"config file not found: {p}")
            if p.suffix == ".toml":
                sources.append(TomlConfigSettingsSource(settings_cls, toml_file=p))
            elif p.suffix in (".yaml", ".yml"):
                sources.append(YamlConfigSettingsSource(settings_cls, yaml_file=p))
            else:
                raise ValueError(f"config file must be .toml, .yaml or .yml: {p}")
        return tuple(sources)


_CONFIG_FILE_OVERRIDE: str | None = None


def parse_assignments(assignments: list[str]) -> dict[str, Any]:
    """Turn ``["channel.mode=rayleigh", "sim.max_slots=100"]`` into a nested dict."""
    out: dict[str, Any] = {}
    for item in assignments:
        if "=" not in item:
            raise ValueError(f"expected KEY=VALUE with a dotted key, got {item!r}")
        key, value = item.split("=", 1)
        parts = [p for p in key.strip().split(".") if p]
        if not parts:
            raise ValueError(f"empty key in {item!r}")
        node = out
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ValueError(f"conflicting assignment for {key!r}")
        node[parts[-1]] = _coerce(value.strip())
    return out


def _coerce(value: str) -> Any:
    """Parse a CLI value as JSON when it looks like JSON, else keep it a string."""
    import json

    try:
        return json.loads(value)
    except ValueError:
        return value


def _deep_merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    merged = dict(base)
    for k, v in extra.items():
        if isinstance(v, dict) and isinstance(merged.get(k), dict):
            merged[k] = _deep_merge(merged[k], v)
        else:
            merged[k] = v
    return merged


def load_settings(
    config_file: str | Path | None = None,
    overrides: dict[str, Any] | None = None,
) -> Settings:
    """Build the effective settings: defaults < file < env < overrides."""
    global _CONFIG_FILE_OVERRIDE
    _CONFIG_FILE_OVERRIDE = str(config_file) if config_file else None
    try:
        base = Settings()
        if not overrides:
            return base
        merged = _deep_merge(base.model_dump(), overrides)
        return Settings.model_validate(merged)
    finally:
        _CONFIG_FILE_OVERRIDE = None
