"""``qbot run``: one robot's process, from the devices in its robot file to the motors.

Opening, in this order and before anything moves: the robot file and the scenario are
validated; every device URL is parsed, its driver found and its options checked; the
signing key is read; the trial log is created and its first records are written and
fsynced (a log target that cannot be written fails here, before any device); then the
radio, the mocap, the signal sensor and last the motor base are opened (a failure closes
what was opened and names the device). With ``failsafe.guard`` (the default) the base's
serial port is owned by a guard process (:mod:`drivers.base_guard`) that stops the wheels
when this process freezes or dies. Every device is wrapped in
:class:`~qbot_runtime.runtime.reopen.Reopening`: a device that fails is reopened with back-off
while the failsafe holds (sensor, radio) or stops (base). Then a
:class:`~qbot_runtime.runtime.loop.FixedRateLoop` runs at 1 / ``sim.dt`` (1 kHz by default) with
absolute deadlines; each tick:

    sensing     poll mocap, wheels, sensor, radio (decode and verify packets)
    estimation  state estimate, particle filter, fusion (15)
    trigger     leader (32), trigger (16)-(17)
    control     consensus (35), torques (5)-(7)
    failsafe    :class:`Supervisor`: RUN / HOLD (braked to rest) / STOP (base stopped)
    io          command the base, broadcast if the trigger fired (RUN only), log

An independent :class:`~qbot_runtime.runtime.failsafe.Watchdog` thread stops the base if the loop
stalls (the guard process covers a frozen or killed process). Signal readings outside the
plausible range (``failsafe.signal_min`` / ``signal_max``) are invalid samples, dropped and
counted before the filter sees them, and so are poses the robot could not have reached
(:class:`~qbot_runtime.runtime.pose_gate.PoseGate`). A trial log that cannot be written is a failsafe cause
(``failsafe.log_error``). SIGINT and SIGTERM end the loop (and interrupt the opening of the
devices); closing stops the base, writes the summary, flushes and closes the log and closes
the devices (base first). SIGUSR1 asks the failsafe to leave STOP (an operator restart;
refused while a cause remains).

:class:`Supervisor` is the part between the step and the motors, a pure function of the
tick's inputs and outputs; ``qbot replay`` runs the same class on a log's inputs.
"""

from __future__ import annotations

import collections
import functools
import gc
import hmac
import math
import os
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np

from qbot_runtime.clocks import MonotonicClock
from qbot_runtime.device_url import driver_class, open_base, open_device, parse_url
from qbot_runtime.errors import ConfigError, QbotError
from qbot_runtime.runtime.failsafe import LOST_CAUSES, Decision, Failsafe, Mode, Observation, Watchdog, command_for
from qbot_runtime.config.limits import check_memory
from qbot_runtime.runtime.loop import FixedRateLoop, StageTimer, pin_cpus, status_line, try_realtime
from qbot_runtime.comm.mavlink_codec import MavlinkCodec, load_key
from qbot_runtime.algorithm.pf_kernels import warm_up
from qbot_runtime.runtime.node import RobotNode
from qbot_runtime.runtime.pose_gate import PoseGate
from qbot_runtime.runtime.station_link import MODE_CODES, StationLink, cause_code
from qbot_runtime.runtime.reopen import wrap
from qbot_runtime.algorithm.robot import RobotCore, TickInput, TickOutput
from qbot_runtime.algorithm.event_trigger import communication_frequency
from qbot_runtime.comm.station_messages import Phase, RobotInfo, RobotStatus
from qbot_runtime.config.robot_file import RobotConfig
from qbot_runtime.logs.channels import RobotLogger, metadata
from qbot_runtime.algorithm.signal_model import SignalModel

KINDS = ("radio", "mocap", "sensor", "base")


class Supervisor:
    """Failsafe decisions and the command that may reach the motors, tick by tick."""

    def __init__(self, core: RobotCore):
        self.core = core
        sc = core.sc
        self.failsafe = Failsafe(sc.failsafe)
        a = sc.arena
        self.arena = (a.x_min, a.x_max, a.y_min, a.y_max)
        self.last_valid = True
        self.last_reading_t: float | None = None
        self.last_t: float | None = None  #: the previous tick's time: a long gap is a stall
        self.braking = False  #: the last decision brakes the wheels (HOLD while running)

    def decide(self, inp: TickInput, out: TickOutput, restart: bool = False, devices: dict | None = None,
               station=None):
        """Returns (decision, command): command None means stop the base.

        ``devices`` is what the runtime knows of its devices beyond the tick's inputs:
        ``{"lost": [kinds], "base_age": s or None, "log_ok": bool, "pose_rejects": n}`` (None:
        all well). In HOLD the command is None too and :attr:`braking` is set: the caller
        brakes the wheels (``MotorBase.brake``) instead of stopping them.
        ``station`` is the tick's :class:`~qbot_runtime.runtime.station_link.StationInputs` of a
        station-run robot (None: no station); before the start the command is always None.
        """
        t = inp.t
        if inp.pose is not None:
            self.last_valid = inp.pose.valid
        if inp.reading is not None:
            self.last_reading_t = t
        est = self.core.estimator  # it keeps the time of the last valid, finite pose
        pose_age = est.age(t) if math.isfinite(est.pose_t) else None
        signal_age = None if self.last_reading_t is None else t - self.last_reading_t
        values = (*out.tau, *out.u) + ((*out.hand, *out.hand_velocity) if out.has_state else ())
        if inp.pose is not None:  # a NaN pose is a broken mocap, not merely a stale one
            values += (inp.pose.x, inp.pose.y, inp.pose.yaw)
        finite = not out.non_finite and all(math.isfinite(v) for v in values)
        dev = devices or {}
        gap = None if self.last_t is None else t - self.last_t
        self.last_t = t
        obs = Observation(t, pose_age, signal_age, pose_valid=self.last_valid,
                          position=out.hand if out.has_state else None, arena=self.arena,
                          finite=finite, restart_requested=restart,
                          base_feedback_age=dev.get("base_age"), lost=frozenset(dev.get("lost", ())),
                          log_ok=dev.get("log_ok", True), tick_gap=gap, stalled=bool(dev.get("stall", False)),
                          station_stop=station is not None and station.stop,
                          station_hold=station is not None and station.hold,
                          station_lost=station is not None and station.lost,
                          pose_rejects=int(dev.get("pose_rejects", 0)))
        dec = self.failsafe.step(obs)
        self.braking = False
        if station is not None and not station.running:
            return dec, None  # waiting for the station's start: the wheels stay at zero
        if dec.mode is Mode.HOLD:
            self.braking = True
            return dec, None
        tau = out.tau if dec.mode is Mode.RUN and out.has_state else None
        return dec, command_for(dec.mode, tau, self.core.model.wheel_torque_max)


def signal_range(sc) -> tuple[float, float]:
    """The plausible signal readings: ``failsafe.signal_min`` / ``signal_max``, or derived.

    Derived bounds: the field's noise-free value (10)/(33) at the closest distance the
    model allows and at twice the arena's diagonal, widened by ``10 sqrt(R) + 10`` on
    each side (R the field's noise variance), so every honest reading of the scenario's
    field lies well inside and a value like 1e300 or a stuck ADC rail does not.
    """
    fs = sc.failsafe
    model = SignalModel.from_config(sc.field)
    a = sc.arena
    far = 2.0 * math.hypot(a.x_max - a.x_min, a.y_max - a.y_min)
    near = sc.field.min_distance
    values = [float(model.mean_from_d2(d * d)) for d in (near, far)]
    margin = 10.0 * math.sqrt(max(sc.field.noise_variance, 0.0)) + 10.0
    lo = min(values) - margin if fs.signal_min is None else fs.signal_min
    hi = max(values) + margin if fs.signal_max is None else fs.signal_max
    if not lo < hi:
        which = "signal_min" if fs.signal_min is not None else "signal_max"
        raise ConfigError(f"leaves no plausible reading: [{lo:g}, {hi:g}] (the unset bound is derived from the field)",
                          source=sc.name, key=f"failsafe.{which}")
    return lo, hi


def station_key_for(rc: RobotConfig, team_key: bytes | None) -> bytes:
    """The key that verifies the station's frames (``station.key_file``); ConfigError when it
    cannot be read or is the team key (a team key holder must not command the team)."""
    path = rc.resolve(rc.file.station.key_file)
    key = load_key(path)
    if team_key is not None and hmac.compare_digest(key, team_key):
        raise ConfigError("the station key is the team key: make one apart (the station signs commands with it, "
                          "and whoever holds the team key must not command the team)", source=str(path),
                          key="station.key_file")
    return key


def check_device_urls(rc: RobotConfig) -> dict[str, str]:
    """Every device URL parsed, its driver found and its options checked, before any opens.

    A driver class may define ``url_options(url)`` or ``check_url(url)`` (a classmethod that
    raises DeviceInitError for a bad option); both are called here. Returns kind -> URL.
    """
    urls = {kind: getattr(rc.devices, kind) for kind in KINDS}
    for kind, url in urls.items():
        parsed = parse_url(url)
        cls = driver_class(kind, parsed.scheme)
        for hook in ("check_url", "url_options"):
            fn = getattr(cls, hook, None)
            if callable(fn):
                try:
                    fn(parsed)
                except NotImplementedError:
                    pass
    return urls


class RobotRuntime:
    """One robot: devices, loop, failsafes, watchdog, log (see the module docstring)."""

    SETTLE = 0.05  #: s between the garbage collection before the loop and its first tick

    def __init__(self, rc: RobotConfig, *, log_path: str | Path | None = None, clock=None,
                 seed: int | None = None, status: bool = True, out=sys.stderr):
        self.rc = rc
        self.sc = rc.scenario
        self.id = rc.robot_id
        self.clock = clock or MonotonicClock()
        self.seed = self.sc.sim.seed * 1000 + self.id if seed is None else seed
        self.log_path = Path(log_path) if log_path else None
        self.status = status
        self.out = out
        self.devices: dict = {}
        self.log = None
        self.logger = None
        self.restart = threading.Event()
        self.stop_event = threading.Event()
        self.k = 0
        self.stats = None
        self.crashed: BaseException | None = None
        self.mode = Mode.RUN
        self.cause = None
        self.events: list[dict] = []  #: device losses and reopenings, guard stops (the summary's record)
        self._pending_events: collections.deque = collections.deque()
        self.invalid_readings = 0
        self.signal_bounds = signal_range(self.sc)
        self.log_error: str | None = None
        self.log_error_t: float | None = None  #: when the loop saw the log fail (its clock)
        self.log_error_detected_after: float | None = None  #: s from the failed write to the loop seeing it
        self._created_log = False
        self._guard_seen: tuple = (None, 0)  # (the opened base, its guard stops seen)
        self._watchdog_seen = 0
        self._conflicts_logged: dict[int, tuple[int, float]] = {}
        self.pose_gate = PoseGate(self.sc)

    # -- opening -------------------------------------------------------------------------
    def open(self) -> "RobotRuntime":
        rc, sc = self.rc, self.sc
        check_memory(sc, 1, source=str(rc.path))
        urls = check_device_urls(rc)
        sec = rc.file.security
        key = load_key(rc.resolve(sec.key_file)) if sec.key_file else None
        if key is None and not sec.allow_unsigned:
            raise ConfigError("no security.key_file and allow_unsigned is false", source=str(rc.path), key="security")
        if rc.file.station is not None:
            station_key_for(rc, key)  # a missing station key, or the team's, fails before any device opens
        self.seed_seq = np.random.SeedSequence(self.seed)
        fs = sc.failsafe
        try:
            self._open_log()
            for kind in KINDS:
                opener = self._opener(kind, urls[kind])
                self.devices[kind] = wrap(kind, opener(), opener, backoff=fs.reopen_backoff,
                                          backoff_max=fs.reopen_max, on_event=self._device_event)
            self._build(key)
        except BaseException:
            self.close_devices()
            self._discard_log()
            raise
        return self

    def _opener(self, kind: str, url: str):
        sc, clock = self.sc, self.clock
        if kind == "base":
            return lambda: open_base(url, sc, clock)
        context = {"radio": {}, "mocap": {"clock": clock}, "sensor": {"clock": clock}}[kind]
        return lambda: open_device(kind, url, **context)

    def _open_log(self) -> None:
        """Create the trial log and write its first records now (ConfigError if it cannot)."""
        if self.log_path is None:
            return
        from qbot_runtime.logs.trial_log import TrialLog

        path = self.log_path
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"cannot create the log folder: {exc.strerror or exc}", source=str(path.parent)) from None
        existed = path.exists()
        self.log = TrialLog(path, metadata=metadata(self.sc, self.id, self.seed_seq, self.rc.path.read_text()))
        self._created_log = not existed

    def _discard_log(self) -> None:
        """Opening failed: close the log; remove it if this run created it (it holds no trial)."""
        log, self.log = self.log, None
        if log is None:
            return
        try:
            log.close()
        except QbotError:
            pass
        if self._created_log and log.path.is_file():
            try:
                log.path.unlink()
            except OSError:
                pass

    def _build(self, key) -> None:
        rc, sc, sec = self.rc, self.sc, self.rc.file.security
        # freshness: synchronised clocks within security.max_age, no stream older than this
        # robot's start, only the team's ids (see qbot_runtime.comm.mavlink_codec)
        st = rc.file.station
        station_keys = None
        if st is not None:
            station_keys = {st.system_id: station_key_for(rc, key)}
        self.codec = MavlinkCodec(self.id, key=key, link_id=sec.link_id, allow_unsigned=sec.allow_unsigned,
                                  max_age_s=sec.max_age, team=[r.id for r in sc.robots],
                                  station_id=None if st is None else st.system_id, sender_keys=station_keys)
        self.link = None if st is None else StationLink(self.id, st.system_id, sc.failsafe.station_timeout,
                                                        start_late_max=st.start_late_max)
        self._status_period = None if st is None else 1.0 / st.status_rate
        self._info_every = None if st is None else st.info_every
        self._next_status = -math.inf
        self._statuses = 0
        self._start_wall = time.time()
        self._last_body = None  # the newest estimated body state (for the status)
        self._moved_logged = False
        self._trial_duration = None
        self.core = RobotCore(sc, self.id, np.random.default_rng(self.seed_seq))
        self.timer = StageTimer(("sensing", "estimation", "trigger", "control", "io"))
        self.core.timer = self.timer
        d = self.devices
        self.node = RobotNode(self.core, d["mocap"], d["sensor"], d["base"], d["radio"], self.codec)
        self.supervisor = Supervisor(self.core)
        self.watchdog = Watchdog(sc.failsafe.watchdog_timeout, on_stall=self._stall, clock=self.clock)
        warm_up()  # compile the particle-filter kernels now, not in the first tick
        if self.log is not None:
            self.logger = RobotLogger(self.log, self.core)

    def _stall(self) -> None:
        """The watchdog thread: the loop has not kicked for watchdog_timeout."""
        try:
            self.devices["base"].stop()
        finally:
            if self.log is not None:
                now = self.clock.now()
                self.log.write("/watchdog", now, {"t": now, "event": "control loop stalled: base stopped",
                                                  "stalls": self.watchdog.stalls})

    def _device_event(self, kind: str, event: str, detail: str) -> None:
        """From a device's reopening thread or the loop: handed to the loop's next tick."""
        self._pending_events.append({"t": self.clock.now(), "device": kind, "event": event, "detail": detail})

    # -- the loop ------------------------------------------------------------------------
    def _device_state(self, t: float) -> dict:
        """What the failsafe needs to know about the devices on this tick."""
        d = self.devices
        lost = [k for k in KINDS if d[k].lost]
        base_age = d["base"].feedback_age(t)
        log = self.log
        if log is not None and self.log_error is None and log.error is not None:
            self.log_error, self.log_error_t = str(log.error), t
            self.log_error_detected_after = t - log.error_time if log.error_time is not None else None
            self._warn(f"the trial log cannot be written ({self.log_error}): failsafe.log_error = "
                       f"{self.sc.failsafe.log_error}")
        state = {"lost": lost, "base_age": base_age, "log_ok": self.log_error is None}
        if self.pose_gate.in_a_row:
            state["pose_rejects"] = self.pose_gate.in_a_row
        # the guard or the watchdog stopped the wheels by itself: this process was frozen or starved
        stalls = self.watchdog.stalls
        if self._guard_stops() or stalls > self._watchdog_seen:
            state["stall"] = True
        self._watchdog_seen = stalls
        return state

    def _check_conflicts(self, t: float) -> None:
        """A robot id heard from a second source (or our own id heard): log it once per id
        and again whenever more of its frames were refused, at most once a second."""
        conflicts = self.node.conflicts
        if not conflicts:
            return
        for rid, rec in conflicts.items():
            seen = self._conflicts_logged.get(rid)
            if seen is not None and (rec.dropped == seen[0] or t - seen[1] < 1.0):
                continue
            self._conflicts_logged[rid] = (rec.dropped, t)
            if seen is None:
                own = " (this robot's own id)" if rid == self.id else ""
                self._warn(f"identity conflict: robot id {rid}{own} heard from {', '.join(rec.sources) or 'a second source'}; "
                           f"frames accepted only from {rec.bound or 'nobody'}")
            if self.log is not None:
                self.log.write("/failsafe", t, {"t": t, "event": "id_conflict", "device": "radio", "robot": rid,
                                                "bound": rec.bound, "sources": dict(rec.sources), "dropped": rec.dropped})

    def _guard_stops(self) -> int:
        """New stops the base's guard made by itself since the last call (per opened base)."""
        dev = self.devices["base"].device  # None while lost
        count = getattr(dev, "link_stop_count", None)
        if dev is None or count is None:
            return 0
        if self._guard_seen[0] is not dev:
            self._guard_seen = (dev, 0)
        new = count - self._guard_seen[1]
        if new > 0:
            reasons = list(dev.link_stops)[-new:]
            for reason in reasons:
                self._device_event("base", "guard_stop", reason)
            self._guard_seen = (dev, count)
        return max(new, 0)

    def _drain_events(self) -> None:
        while self._pending_events:
            ev = self._pending_events.popleft()
            if len(self.events) < 1000:
                self.events.append(ev)
            if self.log is not None:
                if ev["event"] == "guard_stop":
                    self.log.write("/watchdog", ev["t"], ev)
                else:  # lost (with the failsafe cause it raises), reopened, retry_failed
                    cause = LOST_CAUSES[ev["device"]] if ev["event"] == "lost" else None
                    self.log.write("/failsafe", ev["t"], dict(ev, cause=None if cause is None else str(cause)))
            if ev["event"] in ("lost", "reopened"):
                self._warn(f"{ev['device']} {ev['event']}: {ev['detail']}")

    def _plausible(self, inp: TickInput) -> None:
        pose = inp.pose
        if pose is not None:
            gate = self.pose_gate
            anchors = gate.reanchored
            inp.pose = gate.check(pose, stopped=self.mode is Mode.STOP)
            if gate.reanchored != anchors and self.log is not None:
                self.log.write("/failsafe", inp.t, {"t": inp.t, "event": "pose_reanchored", "device": "mocap",
                                                    "pose": [pose.x, pose.y, pose.yaw], "count": gate.reanchored})
            n = gate.rejected
            if inp.pose is None and self.log is not None and (n == 1 or n % 100 == 0 or gate.in_a_row == 1):
                self.log.write("/failsafe", inp.t, {
                    "t": inp.t, "event": "implausible_pose", "device": "mocap", "pose": [pose.x, pose.y, pose.yaw],
                    "last": None if gate.last is None else [gate.last.x, gate.last.y, gate.last.yaw],
                    "count": n, "in_a_row": gate.in_a_row})
        r = inp.reading
        if r is None:
            return
        lo, hi = self.signal_bounds
        if not (math.isfinite(r.value) and lo <= r.value <= hi):
            self.invalid_readings += 1
            if self.log is not None and (self.invalid_readings == 1 or self.invalid_readings % 1000 == 0):
                self.log.write("/failsafe", inp.t, {"t": inp.t, "event": "invalid_reading", "device": "sensor",
                                                    "value": r.value if math.isfinite(r.value) else str(r.value),
                                                    "range": [lo, hi], "count": self.invalid_readings})
            inp.reading = None

    def tick(self, k: int, t: float):
        timer = self.timer
        timer.begin()
        # the time of sensing on the clock the drivers stamp their samples with (the loop's
        # scheduled t can be behind it when a tick is late, which would make poses look fresh)
        t = self.clock.now()
        self._drain_events()
        inp = self.node.sense(t)
        self._plausible(inp)
        inp.may_broadcast = self.mode is Mode.RUN
        timer.mark("sensing")
        link = self.link
        si = None
        if link is not None:
            link.receive(self.node.other_rx, t)
            si = link.before_decide(t)
        if si is None or si.running:
            out = self.core.step(inp)
            if out.has_state:
                self._last_body = self.core.state
        else:  # waiting for the station: the pose is judged, nothing else runs
            body = self.core.estimator.step(t, inp.pose, inp.wheels)
            if body is not None:
                self._last_body = body
            out = TickOutput(t, (0.0, 0.0), None, has_state=False)
        restart = self.restart.is_set()
        if restart:
            self.restart.clear()
        devices = self._device_state(t)
        self._drain_events()  # a device lost while sensing is logged before the transition it causes
        self._check_conflicts(t)
        dec, command = self.supervisor.decide(inp, out, restart or (si is not None and si.restart), devices, si)
        if dec.transition is not None and dec.transition.to_mode is Mode.RUN and dec.transition.from_mode is Mode.STOP:
            self.devices["base"].rearm()  # the operator's restart releases a guard's latch too
        # the step fired only if the last mode was RUN; a lost radio takes no packet
        tx = self.node.act(out, command, hold=self.supervisor.braking, t=t)
        if link is not None:
            link.after_decide(t, dec.mode.name, dec.cause, dec.active)
            self._station_io(t, out, dec, command)
            if (self._trial_duration is not None and link.started_t is not None
                    and t - link.started_t >= self._trial_duration - 0.5 * self.sc.sim.dt):
                self.stop_event.set()
        if self.logger is not None:
            self.logger.tick(k, inp, out, dec, command, restart, self.node.last_rx, tx, devices)
        timer.mark("io")
        self.watchdog.kick()
        self.k = k
        self.mode, self.cause = dec.mode, dec.cause
        if k % 500 == 0 and (self.status or (self.log is not None and k % 1000 == 0)):
            self._report(t, out)
        return None

    # -- the station -----------------------------------------------------------------------
    def _send(self, msg) -> None:
        try:
            self.devices["radio"].send(self.codec.encode(msg))
        except QbotError:  # a full queue or a lost radio: the station resends, the status comes again
            self.node.unsent += 1

    def _station_io(self, t: float, out: TickOutput, dec, command) -> None:
        """Acks at once, the status at station.status_rate, the link's events into the log."""
        link = self.link
        for ack in link.take_acks():
            self._send(ack)
        if link.phase is Phase.RUNNING and command is not None and not self._moved_logged:
            self._moved_logged = True  # the first tick whose torques reach the base: the start skew
            link.note(t, "moving", utc=time.time(), start_time=link.start_at)
        for ev in link.take_events():
            if ev["event"] in ("command", "phase", "station_lost"):
                self._warn(_station_text(ev))
            if self.log is not None:
                self.log.write("/station", ev["t"], ev)
        if t >= self._next_status:
            self._next_status = t + self._status_period
            self._send(self._status(t, out, dec))
            self._statuses += 1
            if self._statuses % self._info_every == 1 or self._info_every == 1:
                self._send(RobotInfo(self.id, int(time.time() - self._start_wall), software_version(),
                                     self.log_path.name if self.log_path else ""))

    def _status(self, t: float, out: TickOutput, dec, phase: Phase | None = None) -> RobotStatus:
        """QBOT_STATUS now; ``phase`` overrides the link's (the last one of a run: ``ended``)."""
        body = self._last_body
        pose = (body.x, body.y, body.theta) if body is not None else (math.nan,) * 3
        tr = self.core.trigger
        loop = getattr(self, "loop", None)
        overruns = loop.stats().overruns if loop is not None else 0
        flags = (RobotStatus.FLAG_LOG_FAILED if self.log_error else 0) | \
                (RobotStatus.FLAG_CONFLICT if self.node.conflict_flags() else 0) | \
                (RobotStatus.FLAG_DEVICE_LOST if any(self.devices[k].lost for k in KINDS) else 0)
        return RobotStatus(self.id, t, pose, out.fused if out.has_state else (math.nan, math.nan), tr.events,
                           overruns, communication_frequency(tr.events, tr.samples), self._battery_mv(),
                           MODE_CODES[dec.mode.name], int(self.link.phase if phase is None else phase),
                           cause_code(dec.cause), flags, out.neighbours)

    def _say_ended(self) -> None:
        """A station-run robot's last status: phase ``ended`` (the station expects no more acks)."""
        if getattr(self, "link", None) is None or "radio" not in self.devices or not hasattr(self, "core"):
            return
        t = self.clock.now()
        stopped = Decision(Mode.STOP, None, None)
        self._send(self._status(t, TickOutput(t, (0.0, 0.0), None, has_state=False), stopped, Phase.ENDED))
        time.sleep(0.05)  # the radio's writer sends it before the port closes

    def _battery_mv(self) -> int:
        try:
            info = self.devices["base"].info()
        except Exception:  # noqa: BLE001 - a base that cannot say: unknown
            return 0
        volts = info.get("battery_v", info.get("voltage_v"))
        return int(round(volts * 1000.0)) if isinstance(volts, (int, float)) and math.isfinite(volts) else 0

    def _warn(self, text: str) -> None:
        if self.status:
            print("\r\033[K", end="", file=self.out)
        print(f"qbot run: {text}", file=self.out, flush=True)

    def _flags(self) -> str | None:
        flags = [f"{k} lost" for k in KINDS if self.devices[k].lost]
        conflict = self.node.conflict_flags()
        if conflict:
            flags.append(conflict)
        if self.log_error is not None:
            flags.append("LOG FAILED")
        if self.invalid_readings:
            flags.append(f"invalid readings {self.invalid_readings}")
        return ", ".join(flags) or None

    def _report(self, t, out) -> None:
        loop = self.loop
        st = loop.stats()
        snap = self.timer.snapshot()
        if self.log is not None and self.k % 1000 == 0:
            self.log.write("/timing", t, {"t": t, "stages": snap, "achieved_rate": st.achieved_rate,
                                          "overruns": st.overruns, "skipped": st.skipped})
        if self.status:
            mode = self.mode.name
            if self.link is not None and self.link.phase is not Phase.RUNNING:
                mode = self.link.phase.name
            line = status_line(mode, st.achieved_rate, st.overruns, snap, out.neighbours,
                               out.fused if out.has_state else None, cause=self.cause)
            flags = self._flags()
            if flags:
                line += f" | {flags}"
            print("\r" + line, end="", file=self.out, flush=True)

    def run(self, duration: float | None = None, realtime: bool = False, cpus=None) -> None:
        if realtime:
            ok, why = try_realtime()
            if not ok:
                print(f"qbot run: warning: {why}", file=self.out)
        if cpus:
            ok, why = pin_cpus(cpus)
            if not ok:
                print(f"qbot run: warning: {why}", file=self.out)
        self.mode = Mode.RUN
        self.loop = FixedRateLoop(1.0 / self.sc.sim.dt, self.clock, self.tick)
        if self.link is not None:  # a station-run robot's duration counts from the station's start
            self._trial_duration, duration = duration, None
        restore_gc = quiet_gc()
        # the collection held the GIL for tens of ms, so the drivers' reader threads hold
        # samples from before it: let them read what came since, or the first tick sees a
        # pose older than mocap_stale and holds for a tick
        time.sleep(self.SETTLE)
        self.watchdog.start()
        try:
            self.stats = self.loop.run(duration=duration, stop_event=self.stop_event)
        except BaseException as exc:
            self.crashed = exc
            raise
        finally:
            restore_gc()
            if self.status:
                print(file=self.out)

    # -- closing -------------------------------------------------------------------------
    def close(self) -> None:
        base = self.devices.get("base")
        if base is not None:
            try:
                base.stop()
            except QbotError:
                pass
        self._say_ended()
        wd = getattr(self, "watchdog", None)
        if wd is not None:
            wd.close()
        try:
            self._close_log()
        finally:
            self.close_devices()

    def _close_log(self) -> None:
        if self.log is None:
            return
        if self.logger is None:  # opened, but the run never built its core
            self._discard_log()
            return
        self._drain_events()
        st = self.stats
        counters = {"bad_packets": self.node.bad_packets, "codec": self.codec.counters.as_dict(),
                    "loop": None if st is None else {"ticks": st.ticks, "overruns": st.overruns,
                                                     "skipped": st.skipped, "achieved_rate": st.achieved_rate},
                    "failsafe_transitions": self.supervisor.failsafe.transition_count,
                    "pf_resamples": self.core.pf.resamples, "pf_reseeds": self.core.pf.reseeds}
        counters.update(self.fault_summary())
        self.summary = self.logger.summary(self.clock.now(), self.sc.source, counters)
        log, self.log = self.log, None
        try:
            log.close()
        except QbotError as exc:
            self.log_error = self.log_error or str(exc)

    def fault_summary(self) -> dict:
        """What went wrong during the run, for the summary and the exit status."""
        fs = self.supervisor.failsafe if hasattr(self, "supervisor") else None
        return {"final_mode": self.mode.name, "final_cause": None if self.cause is None else str(self.cause),
                "transitions": [] if fs is None else [
                    {"t": tr.t, "from": tr.from_mode.name, "to": tr.to_mode.name, "cause": str(tr.cause)}
                    for tr in fs.transitions[-50:]],
                "device_events": self.events[-50:], "invalid_readings": self.invalid_readings,
                "implausible_poses": self.pose_gate.rejected,
                "id_conflicts": {} if not hasattr(self, "node") else
                {str(k): v.as_dict() for k, v in self.node.conflicts.items()},
                "log_error": self.log_error, "log_error_t": self.log_error_t,
                "log_error_detected_after": self.log_error_detected_after}

    def close_devices(self) -> None:
        for kind in ("base", "sensor", "mocap", "radio"):
            dev = self.devices.pop(kind, None)
            if dev is not None:
                try:
                    dev.close()
                except Exception:  # noqa: BLE001 - close the others whatever one says
                    pass

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc):
        self.close()


def quiet_gc(young: int = 50_000):
    """Keep Python's cyclic garbage collector out of the loop's way.

    Everything alive after opening (the modules, numba's compiled kernels, the drivers) is
    moved out of the collector's reach (``gc.freeze``), so a full collection no longer walks
    it: those took 15-37 ms here, twice in 8 s, each a burst of late ticks. The young
    generation is collected after ``young`` allocations instead of 700, so the loop's many
    short-lived objects (freed by reference counting anyway) cost a collection far less often.
    Returns a callable that puts the collector back as it was.
    """
    if os.environ.get("QBOT_GC_DEFAULT"):  # for measuring the difference
        return lambda: None
    before = gc.get_threshold()
    gc.collect()
    gc.freeze()
    gc.set_threshold(young, before[1], before[2])

    def restore() -> None:
        gc.unfreeze()
        gc.set_threshold(*before)
    return restore


def _interrupt(*_):
    raise KeyboardInterrupt


def run_robot(rc: RobotConfig, *, log_path=None, duration=None, realtime=False, cpus=None, status=True) -> dict:
    """The body of ``qbot run``: signals, open, loop, close. Returns the summary.

    While the devices open, SIGINT and SIGTERM interrupt the opening (KeyboardInterrupt:
    what was opened is closed); during the loop they end it cleanly.
    """
    rt = RobotRuntime(rc, log_path=log_path, status=status)
    previous = {}

    def stop(*_):
        rt.stop_event.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, _interrupt)
    previous[signal.SIGUSR1] = signal.signal(signal.SIGUSR1, lambda *_: rt.restart.set())
    try:
        try:
            rt.open()
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, stop)
            rt.run(duration=duration, realtime=realtime, cpus=cpus)
        finally:
            rt.close()  # also after an interrupt right after open(); a no-op after a failed open
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    st = rt.stats
    return {"robot": rt.id, "ticks": st.ticks if st else 0, "achieved_rate": st.achieved_rate if st else 0.0,
            "overruns": st.overruns if st else 0, "summary": getattr(rt, "summary", None),
            "log": str(log_path) if log_path else None, "when": time.strftime("%Y-%m-%d %H:%M:%S"),
            "faults": rt.fault_summary()}


@functools.lru_cache(maxsize=1)
def software_version() -> str:
    """The installed qbot-runtime's version, as a robot's QBOT_INFO reports it."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("qbot-runtime")
    except PackageNotFoundError:
        return "unknown"


def _station_text(ev: dict) -> str:
    if ev["event"] == "command":
        why = f" ({ev['cause']})" if ev.get("cause") and ev["result"] != "done" else ""
        return f"station: {ev['command']} #{ev['seq']}: {ev['result']}{why}"
    if ev["event"] == "phase":
        return f"station: {ev['from']} -> {ev['to']} ({ev['cause']})"
    return f"station: {ev.get('detail', ev['event'])}"
