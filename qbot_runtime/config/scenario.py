"""Scenario configuration: every number of the paper and every reading of it is a key.

A scenario file (``config/paper_case1.yaml`` ...) is YAML whose keys are exactly the fields
below; :func:`load_scenario` validates it strictly (wrong type, missing or unknown key: one
:class:`~qbot_runtime.errors.ConfigError` naming the file, the key and the reason).
``qbot config-keys`` prints every key with its default and its documentation line.

The decisions that the paper leaves open (docs/design.md section 4) are keys here, with the
reading we chose as the default:

==========================  ===========================================================
``field.log_base``          ``e``: the log of (33), (34), (38) is MATLAB's ``log``, natural
``field.noise``             ``uniform``: "rand" is uniform on [0, 1] (mean sqrt(R)/2)
``particle_filter.*``       ESS-triggered resampling with roughening; ``resample_threshold:
                            1.0`` and ``roughening: 0`` is the literal every-step filter
``fusion.include_self``     ``true``: (15) includes the robot's own estimate
``fusion.weights``          ``spread``: (15) weighs each estimate by 1 / spread^2; ``equal`` as printed
``leader.step_reading``     ``per_sample``: x0 <- x0 + lambda (p - x0) each sample of (32)
``leader.informed``         which robots host/hear the virtual leader (a_i0 = 1)
``radio.range``             a_ij = 1 while the robots are within 5 m (time-varying graph)
``trigger.rule``            ``dynamic``: (17) minus a constant epsilon, with Girard's internal
                            variable; ``floor`` without it; ``literal`` (17) as printed
``trigger.hold``            ``linear``: a broadcast position moves on with its broadcast velocity
                            until the next one; ``zero``: it stays put, as printed
``consensus.own_state``     ``current``: (35) takes the robot's own state (and its leader's) now;
                            ``broadcast``: as at its last event t_s^i, as printed
``trigger.min_interval``    a minimum inter-event time (0 = none)
``robots[].position``       initial hand positions (the paper gives none)
==========================  ===========================================================
"""

from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import yaml

from qbot_runtime.errors import ConfigError
from qbot_runtime.config.schema import apply_override, build, key, non_negative, positive, probability, to_data

Vec2 = tuple[float, float]


MIN_DT, MAX_DT = 1e-5, 0.1  #: s; the loop period a robot and the simulator accept
MAX_STEPS = 1e9  #: steps of one run (duration / dt)
MAX_PARTICLES = 100_000_000  #: N; memory decides below that (qbot_runtime.config.limits)
#: a robot's id on the radio is its MAVLink system id: one byte, 0 (broadcast) and 255 (ground
#: stations) taken, so a team on the air has ids 1..254 (:func:`check_on_air`)
RADIO_ID_MAX = 254
#: ids and team size the in-process batch simulator takes, for studies of teams larger than a
#: radio addresses (its views of every pair take about n^3 bytes: 1.1 GB at 1 000; limits.team_bytes)
SIM_ID_MAX = 65535
SIM_TEAM_MAX = 1000


def seconds(hi: float, lo: float | None = None):
    """A check for a duration key: in (0, hi], or [lo, hi] when ``lo`` is given."""
    if lo is None:
        return lambda v: 0 < v <= hi
    return lambda v: lo <= v <= hi


@dataclass(frozen=True)
class FailsafeConfig:
    """Section ``failsafe`` of a scenario."""

    mocap_stale: float = key(0.05, "a pose older than this (s) is stale: HOLD at once (no new acceleration)", (seconds(10), "must be in (0, 10] s"))
    mocap_timeout: float = key(0.5, "no valid pose for this long (s): STOP, wheels commanded to zero", (seconds(60), "must be in (0, 60] s"))
    signal_timeout: float = key(1.0, "no signal sample for this long (s): HOLD until one arrives", (seconds(60), "must be in (0, 60] s"))
    watchdog_timeout: float = key(0.2, "the control loop silent for this long (s): the watchdog stops the base", (seconds(10), "must be in (0, 10] s"))
    geofence_margin: float = key(0.5, "STOP when the pose leaves the arena grown by this margin, m", (lambda v: 0 <= v <= 100, "must be in [0, 100] m"))
    start_mode: Literal["run", "stop"] = key("run", "'run', or 'stop': wait for the operator's restart before moving")
    hold_timeout: float = key(3.0, "a HOLD (the wheels braked to rest and held at zero) that lasts this long (s) becomes a STOP; the wait for a first pose excepted", (seconds(3600), "must be in (0, 3600] s"))
    hold_decel: float = key(1.5, "HOLD brakes the wheels to rest at this deceleration, m/s^2 on the faster wheel (never gentler than the e-stop's 1.5; the wheels' own limit may be lower)", (lambda v: math.isfinite(v) and 1.5 <= v <= 20.0, "must be in [1.5, 20] m/s^2"))
    base_timeout: float = key(0.5, "no feedback from the base for this long (s), once it has reported: STOP", (seconds(60), "must be in (0, 60] s"))
    log_error: Literal["hold", "stop", "run"] = key("hold", "when the trial log cannot be written (disk full, I/O error): 'hold', 'stop', or 'run' on unlogged")
    guard: bool = key(True, "qbot run hands the base's serial port to a guard process that stops the wheels when the run's process freezes or dies")
    guard_timeout: float = key(0.2, "the guard stops the wheels when no set-point came for this long (s) while they move", (seconds(10, 0.02), "must be in [0.02, 10] s"))
    reopen_backoff: float = key(0.1, "first wait (s) before reopening a lost device; doubled after each failed try", (seconds(60), "must be in (0, 60] s"))
    reopen_max: float = key(0.25, "longest wait (s) between two tries to reopen a lost device (a device replugged within 2 s is back before hold_timeout)", (seconds(600), "must be in (0, 600] s"))
    pose_margin: float = key(0.5, "a pose is implausible when it implies a speed over robot_model.v_max (or a yaw rate over omega_max) times 1 + this since the last accepted pose", (lambda v: math.isfinite(v) and 0 <= v <= 10, "must be in [0, 10]"))
    pose_slack: float = key(0.003, "m a pose may move beyond that speed (on top of 6 sqrt(2) mocap.noise_position)", (lambda v: math.isfinite(v) and 0 <= v <= 1, "must be in [0, 1] m"))
    pose_yaw_slack: float = key(0.02, "rad a pose may turn beyond omega_max (on top of 6 sqrt(2) mocap.noise_yaw)", (lambda v: math.isfinite(v) and 0 <= v <= math.pi, "must be in [0, pi] rad"))
    pose_rejects: int = key(3, "implausible poses in a row that make a HOLD (mocap_implausible); a lone one is dropped and the run goes on", (lambda v: isinstance(v, int) and 1 <= v <= 1000, "must be an integer in [1, 1000]"))
    signal_min: float | None = key(None, "readings below this are invalid samples, not filter inputs; null: derived from the field over the arena")
    signal_max: float | None = key(None, "readings above this are invalid samples, not filter inputs; null: derived from the field over the arena")
    station_timeout: float = key(1.0, "a station-run robot that has not heard the station's heartbeat for this long (s) once started: failsafe.station_lost (no station configured: off)", (seconds(60, 0.05), "must be in [0.05, 60] s"))
    station_lost: Literal["hold", "stop"] = key("stop", "what the loss of the station's heartbeat does: 'stop' (latched: the operator's RESTART), or 'hold' (braked to rest until it is heard again; a STOP after hold_timeout)")

    def validate(self):
        if not self.mocap_stale < self.mocap_timeout:
            return "mocap_stale", "must be less than failsafe.mocap_timeout"
        if not self.reopen_backoff <= self.reopen_max:
            return "reopen_backoff", "must be at most failsafe.reopen_max"
        for name in ("signal_min", "signal_max"):
            v = getattr(self, name)
            if v is not None and not math.isfinite(v):
                return name, "must be a finite number or null"
        if self.signal_min is not None and self.signal_max is not None and not self.signal_min < self.signal_max:
            return "signal_min", "must be less than failsafe.signal_max"
        return None


@dataclass(frozen=True)
class SimSection:
    dt: float = key(0.001, "control and simulation period in s (Table 1: 0.001); 1e-5 to 0.1 (100 kHz to 10 Hz)", (lambda v: MIN_DT <= v <= MAX_DT, f"must be in [{MIN_DT:g}, {MAX_DT:g}] s"))
    duration: float = key(20.0, "simulated time of one run in s (Table 1: 20)", (positive, "must be > 0"))
    seed: int = key(0, "base seed; run k of `qbot sim --runs N` uses seed + k")
    record_every: float = key(0.05, "interval in s between recorded trajectory samples", (positive, "must be > 0"))
    backend: Literal["auto", "world", "batch"] = key("auto", "in-process simulator: 'world' (one RobotCore per robot behind simulated devices), 'batch' (all robots in arrays, same algorithm, same numbers to rounding), 'auto' = batch when the scenario allows it and no logs are written")


@dataclass(frozen=True)
class ArenaSection:
    x_min: float = key(0.0, "search area, m")
    x_max: float = key(30.0, "search area, m")
    y_min: float = key(0.0, "search area, m")
    y_max: float = key(30.0, "search area, m")

    def validate(self):
        if not self.x_min < self.x_max:
            return "x_max", "must be greater than arena.x_min"
        if not self.y_min < self.y_max:
            return "y_max", "must be greater than arena.y_min"
        return None

    def contains(self, p) -> bool:
        return self.x_min <= p[0] <= self.x_max and self.y_min <= p[1] <= self.y_max


@dataclass(frozen=True)
class FieldSection:
    ref_power: float = key(0.001, "the 0.001 inside 10 x log(0.001) of (33), (34), (38)", (positive, "must be > 0"))
    ref_gain: float = key(10.0, "the factor 10 of 10 x log(0.001)")
    path_coeff: float = key(1.96, "the factor 1.96 of 1.96 x log(||x - r||)")
    log_base: Literal["e", "10"] = key("e", "base of 'log': 'e' (MATLAB's log, our reading) or '10'")
    noise_variance: float = key(5.0, "R of the field's noise term sqrt(R) x rand: 5 in (33), 8 in (34), 0 in (38)", (non_negative, "must be >= 0"))
    noise: Literal["uniform", "gaussian", "none"] = key("uniform", "'rand' of (33): uniform on [0,1] (paper), zero-mean unit gaussian, or none")
    min_distance: float = key(0.01, "distances below this (m) are clamped so log stays finite",
                              (lambda v: math.isfinite(v) and v >= 1e-6, "must be finite and at least 1e-6 m (a squared distance must stay a normal number)"))


@dataclass(frozen=True)
class RobotModelSection:
    mass: float = key(2.92, "m_i, kg (Table 5)", (positive, "must be > 0"))
    hand_offset: float = key(0.126, "L_i, m (Table 5): hand point ahead of the wheel axle", (positive, "must be > 0"))
    inertia: float = key(0.05, "J_i, kg m^2 (Table 5)", (positive, "must be > 0"))
    wheel_radius: float = key(0.03, "b, m (Table 5)", (positive, "must be > 0"))
    axle_length: float = key(0.252, "l, m (Table 5)", (positive, "must be > 0"))
    wheel_inertia: float = key(0.002, "J_wheel, kg m^2 (Table 5)", (positive, "must be > 0"))
    v_max: float = key(3.0, "|nu| limit of the base in m/s (Table 1 velocity range [-3, 3])", (positive, "must be > 0"))
    omega_max: float = key(20.0, "|omega| limit of the base in rad/s", (positive, "must be > 0"))
    wheel_torque_max: float = key(5.0, "commanded wheel torques are clamped to +-this (N m)", (positive, "must be > 0"))


@dataclass(frozen=True)
class RobotSection:
    id: int = key(doc="robot id: its MAVLink system id on the radio, 1..254 (the batch simulator takes up to 65535)",
                  check=(lambda v: 1 <= v <= SIM_ID_MAX, f"must be in 1..{RADIO_ID_MAX} (1..{SIM_ID_MAX} in the batch simulator)"))
    position: Vec2 = key(doc="initial hand position x_i(0), m (the paper gives none)")
    velocity: Vec2 = key((0.1, 0.1), "initial hand velocity v_i(0), m/s (section 4.2: 0.1, 0.1)")
    offset: Vec2 = key((0.0, 0.0), "formation offset d_i of (35), m")
    heading: float | None = key(None, "initial heading, rad; null = along the initial velocity")


@dataclass(frozen=True)
class PaperRow:
    id: int = key(doc="robot id")
    fre_mean: float = key(doc="paper's mean fre_i, %")
    fre_std: float = key(doc="paper's standard deviation of fre_i, %")
    le_mean: float = key(doc="paper's mean LE_i, m")
    le_std: float = key(doc="paper's standard deviation of LE_i, m")


@dataclass(frozen=True)
class ParticleFilterSection:
    particles: int = key(10000, "N (Table 2); at most 1e8, and what the machine's memory holds (about 160 bytes a particle)", (lambda v: 0 < v <= MAX_PARTICLES, f"must be in 1..{MAX_PARTICLES}"))
    noise_variance: float = key(5.0, "R of (11) and (12)", (positive, "must be > 0"))
    predict_noise: Literal["uniform", "gaussian", "none"] = key("uniform", "'rand' of (11): uniform on [0,1] (paper), gaussian or none")
    draws: Literal["generator", "counter"] = key("generator", "where the filter's per-particle draws come from: 'generator' (the robot's numpy generator, one draw after another: the numbers of every earlier version), or 'counter' (a counter-based stream keyed once from that generator: SplitMix64 of the draw's index, computed inside the weighing loop, and the roughening's gaussians by Box-Muller on it; faster, the same statistics, other numbers); the initial cloud, the resampling offset and re-seeds always come from the generator")
    resample_threshold: float = key(0.5, "resample when ESS < this x N; 1.0 resamples every step as the paper's text", (probability, "must be in [0, 1]"))
    resampler: Literal["systematic", "stratified", "multinomial"] = key("systematic", "resampling scheme")
    roughening: float = key(0.2, "K of roughening jitter sigma = K x E x N^(-1/2) after a resample, E the cloud's extent (0 = off); 0.2 keeps the cloud from collapsing while the robots stand still (0.05 left 1 run in 3 of case 1 beyond 0.3 m)", (non_negative, "must be >= 0"))
    min_jitter: float = key(0.01, "floor of the roughening sigma in m, so a collapsed cloud can still move (0.002 let one creep 0.24 m in 10 s)", (non_negative, "must be >= 0"))
    reseed_after: int = key(100, "the detector: after this many ticks in a row in which the team's fusion leaves the robot's own estimate out (fusion.gate), part of its cloud is drawn again around the team's estimate (0 = never)", (lambda v: v >= 0, "must be >= 0"))
    reseed_fraction: float = key(0.5, "fraction of the particles a re-seed draws again (every 1/fraction-th), gaussian about the team's estimate with its spread (at least fusion.min_spread) per axis", (lambda v: 0.0 < v <= 1.0, "must be in (0, 1]"))


@dataclass(frozen=True)
class FusionSection:
    include_self: bool = key(True, "include the robot's own estimate in (15) (a_ii = 1)")
    share: Literal["own", "fused"] = key("own", "estimate put in packets: own p_s of (14) as (15) reads, or fused p'_s as Algorithm 1 reads")
    weights: Literal["spread", "equal"] = key("spread", "weights of (15): 'spread' (each estimate by the inverse square of its cloud's spread, sent in the packet: inverse-variance weighting), or 'equal' (a_ij = 1, as printed)")
    min_spread: float = key(0.05, "with weights 'spread', a spread below this counts as this, m (a collapsed cloud does not outweigh every other)", (positive, "must be > 0"))
    gate: float = key(3.0, "with weights 'spread' and three estimates or more, leave out the estimate farthest from the fusion of the others while it is more than this many standard deviations from it (0 = keep all)", (non_negative, "must be >= 0"))


@dataclass(frozen=True)
class LeaderSection:
    offset: Vec2 = key((1.0 / 3.0, 1.0 / 3.0), "d_0 of (35), m (section 4.2: [1/3, 1/3])")
    step: float = key(0.001, "lambda of (32) (Table 2: 0.001)", (positive, "must be > 0"))
    step_reading: Literal["per_sample", "per_second"] = key("per_sample", "lambda per sample: x0 += lambda (p - x0) each dt (v0 = lambda/dt (p - x0)); per_second: v0 = lambda (p - x0)")
    v_max: float = key(3.0, "|v0| saturation, m/s", (positive, "must be > 0"))
    informed: list[int] = key([], "ids of robots that run a copy of the virtual leader (a_i0 = 1); empty = all")


@dataclass(frozen=True)
class ConsensusSection:
    alpha: float = key(17.0, "alpha (Table 2)", (positive, "must be > 0"))
    beta: float = key(22.0, "beta (Table 2)", (positive, "must be > 0"))
    u_max: float = key(50.0, "|u_i| saturation, m/s^2 (keeps commands finite and bounded)", (positive, "must be > 0"))
    own_state: Literal["current", "broadcast"] = key("current", "the robot's own state in (35): 'current' (its hand state and its leader's now: they need no radio), or 'broadcast' (as at its last event t_s^i, as printed)")


@dataclass(frozen=True)
class TriggerSection:
    gamma: float = key(0.1, "gamma of (17) (Table 2)", (positive, "must be > 0"))
    rule: Literal["literal", "floor", "dynamic"] = key("dynamic", "'literal': (17) as written; 'floor': (17) minus a constant epsilon; 'dynamic': the floor rule with Girard's internal variable eta (fire when theta g_i > eta)")
    floor: float = key(1.0, "epsilon subtracted from g_i with rules 'floor' and 'dynamic'", (non_negative, "must be >= 0"))
    theta: float = key(0.01, "theta of rule 'dynamic', s: fire when theta g_i > eta (the larger, the nearer the floor rule)", (positive, "must be > 0"))
    decay: float = key(1.0, "lambda of rule 'dynamic', 1/s: eta' = -lambda eta - g_i", (positive, "must be > 0"))
    eta0: float = key(0.0, "eta at t = 0 of rule 'dynamic'", (non_negative, "must be >= 0"))
    hold: Literal["linear", "zero"] = key("linear", "what a broadcast state means until the next: 'linear' (the position moves on with the broadcast velocity, x_j + v_j (t - t_received), in (35) and in the drift e_x of (17)), or 'zero' (held, as printed)")
    horizon: float = key(0.5, "with hold 'linear', a broadcast position is moved on for at most this long after it was sent or received, s (a silent neighbour is not extrapolated for ever)", (positive, "must be > 0"))
    min_interval: float = key(0.0, "minimum time between two events of a robot, s (0 = none)", (non_negative, "must be >= 0"))
    heartbeat: float = key(0.0, "broadcast at least this often, s, so neighbours do not time out (0 = never)", (non_negative, "must be >= 0"))
    m_norm: float | None = key(None, "||M|| of (17); null = computed each tick from the robot's view of the graph")


@dataclass(frozen=True)
class RadioSection:
    range: float = key(5.0, "communication distance, m (Table 1): a_ij = 1 while closer", (positive, "must be > 0"))
    loss: float = key(0.0, "probability that a packet is lost (simulated channel)", (probability, "must be in [0, 1]"))
    latency: float = key(0.0, "delivery delay of a packet, s (simulated channel)", (non_negative, "must be >= 0"))
    neighbour_timeout: float = key(0.0, "a neighbour not heard for this long leaves the graph, s (0 = never)", (non_negative, "must be >= 0"))
    rx_budget: int | None = key(None, "radio frames read and decoded per tick at most (a flood beyond it is left to the radio, which drops it, counted); null = team size + 1", (lambda v: v >= 1, "must be >= 1"))

    def frame_budget(self, team_size: int) -> int:
        """Frames a robot reads and decodes per tick: ``rx_budget``, or by default one per
        other robot (each sends at most one a tick) plus 2, so that what a late tick left
        queued is read in the next ones. Under a flood each frame read costs the loop
        3-10 us."""
        if self.rx_budget is not None:
            return self.rx_budget
        return max(0, int(team_size) - 1) + 2


@dataclass(frozen=True)
class MocapSection:
    rate: float = key(1000.0, "pose frames per second (OptiTrack streams 120 by default)", (positive, "must be > 0"))
    noise_position: float = key(0.0, "standard deviation of position noise, m", (non_negative, "must be >= 0"))
    noise_yaw: float = key(0.0, "standard deviation of yaw noise, rad", (non_negative, "must be >= 0"))
    latency: float = key(0.0, "pose age on arrival, s", (non_negative, "must be >= 0"))
    drop_probability: float = key(0.0, "probability that a frame is lost", (probability, "must be in [0, 1]"))


@dataclass(frozen=True)
class SensorSection:
    rate: float = key(1000.0, "signal readings per second", (positive, "must be > 0"))


@dataclass(frozen=True)
class EstimatorSection:
    mode: Literal["direct", "kalman"] = key("direct", "'direct': latest pose and wheel speeds as they are; 'kalman': filterpy KF over pose and wheel speeds")
    accel_noise: float = key(2.0, "KF process noise: white acceleration density, m/s^2", (positive, "must be > 0"))
    yaw_accel_noise: float = key(10.0, "KF process noise: white angular acceleration density, rad/s^2", (positive, "must be > 0"))
    position_noise: float = key(0.002, "KF: standard deviation of a mocap position, m", (positive, "must be > 0"))
    yaw_noise: float = key(0.01, "KF: standard deviation of a mocap yaw, rad", (positive, "must be > 0"))
    wheel_speed_noise: float = key(0.02, "KF: standard deviation of nu from the wheels, m/s (omega scaled by 2/l)", (positive, "must be > 0"))


@dataclass(frozen=True)
class Scenario:
    name: str = key(doc="scenario name, shown in tables and plots")
    source: Vec2 = key(doc="true signal source position r, m (section 4.2: [15, 15])")
    robots: list[RobotSection] = key(doc="the team: one entry per robot")
    description: str = key("", "free text")
    sim: SimSection = key(SimSection(), "simulation timing")
    arena: ArenaSection = key(ArenaSection(), "search area (section 4.1: 30 m x 30 m)")
    field: FieldSection = key(FieldSection(), "signal field model, eqs. (33), (34), (38)")
    robot_model: RobotModelSection = key(RobotModelSection(), "Qbot parameters, Table 5")
    particle_filter: ParticleFilterSection = key(ParticleFilterSection(), "eqs. (11)-(14)")
    fusion: FusionSection = key(FusionSection(), "eq. (15)")
    leader: LeaderSection = key(LeaderSection(), "virtual leader, eqs. (8), (32)")
    consensus: ConsensusSection = key(ConsensusSection(), "controller, eqs. (18), (35)")
    trigger: TriggerSection = key(TriggerSection(), "event trigger, eqs. (16), (17)")
    radio: RadioSection = key(RadioSection(), "communication graph and simulated channel")
    mocap: MocapSection = key(MocapSection(), "pose source (simulated OptiTrack)")
    sensor: SensorSection = key(SensorSection(), "signal sensor")
    estimator: EstimatorSection = key(EstimatorSection(), "robot state from mocap and wheels")
    failsafe: FailsafeConfig = key(FailsafeConfig(), "RUN/HOLD/STOP timeouts and the geofence (docs/design.md section 7)")
    paper_table_name: str = key("", "which paper table `paper_table` reproduces, e.g. 'Table 3'")
    paper_table: list[PaperRow] = key([], "the paper's reported results, printed beside ours")

    def validate(self):
        if not self.robots:
            return "robots", "must list at least one robot"
        if len(self.robots) > SIM_TEAM_MAX:
            return "robots", f"a team of {len(self.robots)} robots: at most {SIM_TEAM_MAX}"
        ids = [r.id for r in self.robots]
        if len(set(ids)) != len(ids):
            return "robots", f"robot ids must be unique, got {ids}"
        if not self.arena.contains(self.source):
            return "source", f"{list(self.source)} lies outside the arena [{self.arena.x_min}, {self.arena.x_max}] x [{self.arena.y_min}, {self.arena.y_max}]"
        for i, r in enumerate(self.robots):
            if not self.arena.contains(r.position):
                return f"robots.{i}.position", f"{list(r.position)} lies outside the arena"
        unknown = sorted(set(self.leader.informed) - set(ids))
        if unknown:
            return "leader.informed", f"names robots that are not in the team: {unknown}"
        if self.sim.record_every < self.sim.dt:
            return "sim.record_every", "must be >= sim.dt"
        if self.sim.duration / self.sim.dt > MAX_STEPS:
            return "sim.duration", f"is {self.sim.duration / self.sim.dt:.3g} steps of sim.dt; at most {MAX_STEPS:g}"
        fs = self.failsafe
        for name in ("watchdog_timeout", "guard_timeout", "mocap_stale"):  # a tick late by one period is not a fault
            if getattr(fs, name) < 2 * self.sim.dt:
                return f"failsafe.{name}", f"must be at least two control periods (2 x sim.dt = {2 * self.sim.dt:g} s)"
        return None

    # -- derived -----------------------------------------------------------------------
    def robot(self, robot_id: int) -> RobotSection:
        for r in self.robots:
            if r.id == robot_id:
                return r
        raise ConfigError(f"no robot with id {robot_id} (ids: {[r.id for r in self.robots]})", key="robots")

    def informed(self, robot_id: int) -> bool:
        """a_i0 of the paper: does robot ``robot_id`` hear (host) the virtual leader."""
        return not self.leader.informed or robot_id in self.leader.informed

    @property
    def steps(self) -> int:
        return int(math.floor(self.sim.duration / self.sim.dt + 1e-9))


def read_text(path: str | Path) -> str:
    """A configuration file's text; ConfigError naming the file if it is missing, unreadable
    or not UTF-8."""
    source = str(path)
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise ConfigError("file not found", source=source) from None
    except IsADirectoryError:
        raise ConfigError("is a folder, not a file", source=source) from None
    except OSError as exc:
        raise ConfigError(f"cannot read ({exc.strerror})", source=source) from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data[:exc.start].count(b"\n") + 1
        raise ConfigError(f"not UTF-8 text (byte 0x{data[exc.start]:02x} on line {line})", source=source) from None


def read_mapping(path: str | Path) -> dict:
    """A configuration file's YAML mapping; ConfigError naming the file (and the line) when it
    cannot be read, is not valid YAML or is not a mapping."""
    source = str(path)
    text = read_text(path)
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(exc, "problem", None) or exc.__class__.__name__
        raise ConfigError(f"not valid YAML{where}: {problem}", source=source) from None
    if not isinstance(data, dict):
        raise ConfigError("must be a YAML mapping of keys", source=source)
    return data


def load_scenario(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> Scenario:
    """Read, override and validate a scenario file. Raises ConfigError with file and key."""
    source = str(path)
    data = read_mapping(path)
    if not overrides:
        return build(Scenario, data, "", source)
    as_written = build(Scenario, copy.deepcopy(data), "", source)
    for assignment in overrides:
        apply_override(data, assignment, Scenario, source)
    return _relabel(build(Scenario, data, "", source), as_written, overrides)


#: settings that change no number of a run: overriding them keeps the scenario the paper's
NEUTRAL_KEYS = ("name", "description", "sim.backend", "sim.record_every", "paper_table", "paper_table_name")


def changed_keys(sc: Scenario, reference: Scenario) -> list[str]:
    """The dotted keys whose values differ between two scenarios (lists compared whole)."""
    a, b = _flatten(to_data(sc)), _flatten(to_data(reference))
    return sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))


def _flatten(data, prefix: str = "") -> dict:
    if isinstance(data, dict):
        out = {}
        for k, v in data.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: data}


def _relabel(sc: Scenario, as_written: Scenario, overrides) -> Scenario:
    """A scenario whose overrides change its numbers is no longer the file's: its name says
    which keys were set, and the paper's table (which belongs to the file's settings) goes."""
    changed = [k for k in changed_keys(sc, as_written)
               if not any(k == n or k.startswith(n + ".") for n in NEUTRAL_KEYS)]
    if not changed or sc.name != as_written.name:
        return sc
    shown = [o.strip() for o in overrides if any(o.split("=", 1)[0].strip() == k or k.startswith(o.split("=", 1)[0].strip() + ".") for k in changed)]
    keep_table = any(o.split("=", 1)[0].strip().startswith("paper_table") for o in overrides)  # the user's own
    return dataclasses.replace(sc, name=f"{sc.name} [{', '.join(shown or changed)}]",
                               paper_table=sc.paper_table if keep_table else [],
                               paper_table_name=sc.paper_table_name if keep_table else "")


def check_on_air(scenario: Scenario, what: str, source: str | None = None) -> None:
    """Raise ConfigError unless every robot of ``scenario`` has an id a radio can carry (1..254).

    ``what`` names what puts the team on the air (a robot file, the station, the per-robot
    simulator, whose robots talk MAVLink to each other), for the message.
    """
    for i, r in enumerate(scenario.robots):
        if r.id > RADIO_ID_MAX:
            raise ConfigError(f"robot id {r.id} is over {RADIO_ID_MAX}: {what} puts the team on the air, where a "
                              f"robot's id is its one-byte MAVLink system id (only the batch simulator, sim.backend auto "
                              f"or batch, runs larger ids)",
                              source=source, key=f"robots.{i}.id")


def grid_team(scenario: Scenario, n: int, spacing: float = 1.0, cols: int | None = None) -> Scenario:
    """``scenario`` with its team replaced by ``n`` robots on a grid, in formation.

    Robot k (id k + 1) starts at the first robot's position plus (column, row) x ``spacing``
    (``cols`` robots a row, by default the square root of n rounded up), with that as its
    formation offset and the first robot's initial velocity: a team for benchmarks and
    scaling tests. Raises ConfigError if the grid leaves the arena.
    """
    import dataclasses

    if not 1 <= n <= SIM_TEAM_MAX:
        raise ConfigError(f"a team of {n} robots: from 1 to {SIM_TEAM_MAX}", key="robots")
    first = scenario.robots[0]
    cols = cols or math.ceil(math.sqrt(n))
    robots = []
    for k in range(n):
        off = ((k % cols) * spacing, (k // cols) * spacing)
        pos = (first.position[0] + off[0], first.position[1] + off[1])
        if not scenario.arena.contains(pos):
            raise ConfigError(f"robot {k + 1} would start at {list(pos)}, outside the arena",
                              key=f"robots.{k}.position")
        robots.append(RobotSection(id=k + 1, position=pos, velocity=tuple(first.velocity), offset=off))
    return dataclasses.replace(scenario, robots=robots)
