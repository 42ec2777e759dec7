"""``qbot run``: one robot's process, from the devices in its robot file to the motors.

Opening, in this order and before anything moves: the robot file and the scenario are
validated; every device URL is parsed and its driver found; the signing key is read; then
the radio, the mocap, the signal sensor and last the motor base are opened (a failure closes
what was opened and names the device). Then a :class:`~qbot_runtime.loop.FixedRateLoop`
runs at 1 / ``sim.dt`` (1 kHz by default) with absolute deadlines; each tick:

    sensing     poll mocap, wheels, sensor, radio (decode and verify packets)
    estimation  state estimate, particle filter, fusion (15)
    trigger     leader (32), trigger (16)-(17)
    control     consensus (35), torques (5)-(7)
    failsafe    :class:`Supervisor`: RUN / HOLD (u = 0) / STOP (base stopped)
    io          command the base, broadcast if the trigger fired (RUN only), log

An independent :class:`~qbot_runtime.failsafe.Watchdog` stops the base if the loop stalls.
SIGINT and SIGTERM end the loop; closing stops the base, writes the summary, flushes and
closes the log and closes the devices (base first). SIGUSR1 asks the failsafe to leave STOP
(an operator restart; refused while a cause remains).

:class:`Supervisor` is the part between the step and the motors, a pure function of the
tick's inputs and outputs; ``qbot replay`` runs the same class on a log's inputs.
"""

from __future__ import annotations

import math
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np

from .clocks import MonotonicClock
from .device_url import driver_class, open_device, parse_url
from .errors import ConfigError, QbotError
from .failsafe import Failsafe, Mode, Observation, Watchdog, command_for
from .loop import FixedRateLoop, StageTimer, pin_cpus, status_line, try_realtime
from .mavlink_codec import MavlinkCodec, load_key
from .pf_kernels import warm_up
from .node import RobotNode
from .robot import RobotCore, TickInput, TickOutput
from .robot_config import RobotConfig
from .runtime_log import RobotLogger, metadata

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

    def decide(self, inp: TickInput, out: TickOutput, restart: bool = False):
        """Returns (decision, command): command None means stop the base."""
        t = inp.t
        if inp.pose is not None:
            self.last_valid = inp.pose.valid
        if inp.reading is not None:
            self.last_reading_t = t
        est = self.core.estimator  # it keeps the time of the last valid, finite pose
        pose_age = est.age(t) if math.isfinite(est.pose_t) else None
        signal_age = None if self.last_reading_t is None else t - self.last_reading_t
        values = (*out.tau, *out.u) + ((*out.hand, *out.hand_velocity) if out.has_state else ())
        finite = not out.non_finite and all(math.isfinite(v) for v in values)
        obs = Observation(t, pose_age, signal_age, pose_valid=self.last_valid,
                          position=out.hand if out.has_state else None, arena=self.arena,
                          finite=finite, restart_requested=restart)
        dec = self.failsafe.step(obs)
        if dec.mode is Mode.RUN and out.has_state:
            tau = out.tau
        elif dec.mode is Mode.HOLD and out.has_state:
            tau = self.core.hold_torques()
        else:
            tau = None
        return dec, command_for(dec.mode, tau, self.core.model.wheel_torque_max)


class RobotRuntime:
    """One robot: devices, loop, failsafes, watchdog, log (see the module docstring)."""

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
        self.restart = threading.Event()
        self.stop_event = threading.Event()
        self.k = 0
        self.stats = None
        self.crashed: BaseException | None = None

    # -- opening -------------------------------------------------------------------------
    def open(self) -> "RobotRuntime":
        rc, sc = self.rc, self.sc
        urls = {kind: getattr(rc.devices, kind) for kind in KINDS}
        for kind, url in urls.items():  # every URL and driver before any device opens
            driver_class(kind, parse_url(url).scheme)
        sec = rc.file.security
        key = load_key(rc.resolve(sec.key_file)) if sec.key_file else None
        if key is None and not sec.allow_unsigned:
            raise ConfigError("no security.key_file and allow_unsigned is false", source=str(rc.path), key="security")
        context = {"radio": {}, "mocap": {"clock": self.clock}, "sensor": {"clock": self.clock},
                   "base": {"robot_model": sc.robot_model, "clock": self.clock}}
        try:
            for kind in KINDS:
                self.devices[kind] = open_device(kind, urls[kind], **context[kind])
            self._build(key)
        except BaseException:
            self.close_devices()
            raise
        return self

    def _build(self, key) -> None:
        rc, sc, sec = self.rc, self.sc, self.rc.file.security
        self.codec = MavlinkCodec(self.id, key=key, link_id=sec.link_id, allow_unsigned=sec.allow_unsigned)
        self.seed_seq = np.random.SeedSequence(self.seed)
        self.core = RobotCore(sc, self.id, np.random.default_rng(self.seed_seq))
        self.timer = StageTimer(("sensing", "estimation", "trigger", "control", "io"))
        self.core.timer = self.timer
        d = self.devices
        self.node = RobotNode(self.core, d["mocap"], d["sensor"], d["base"], d["radio"], self.codec)
        self.supervisor = Supervisor(self.core)
        self.watchdog = Watchdog(sc.failsafe.watchdog_timeout, on_stall=self._stall, clock=self.clock)
        warm_up()  # compile the particle-filter kernels now, not in the first tick
        if self.log_path is not None:
            from .trial_log import TrialLog

            self.log_path.parent.mkdir(parents=True, exist_ok=True)
            self.log = TrialLog(self.log_path, metadata=metadata(sc, self.id, self.seed_seq, rc.path.read_text()))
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

    # -- the loop ------------------------------------------------------------------------
    def tick(self, k: int, t: float):
        timer = self.timer
        timer.begin()
        # the time of sensing on the clock the drivers stamp their samples with (the loop's
        # scheduled t can be behind it when a tick is late, which would make poses look fresh)
        t = self.clock.now()
        inp = self.node.sense(t)
        inp.may_broadcast = self.mode is Mode.RUN
        timer.mark("sensing")
        out = self.core.step(inp)
        restart = self.restart.is_set()
        if restart:
            self.restart.clear()
        dec, command = self.supervisor.decide(inp, out, restart)
        tx = self.node.act(out, command, hold=dec.mode is Mode.HOLD)  # the step fired only if the last mode was RUN
        if self.log is not None:
            self.logger.tick(k, inp, out, dec, command, restart, self.node.last_rx, tx)
        timer.mark("io")
        self.watchdog.kick()
        self.k = k
        self.mode = dec.mode
        if k % 500 == 0 and (self.status or (self.log is not None and k % 1000 == 0)):
            self._report(t, out)
        return None

    def _report(self, t, out) -> None:
        loop = self.loop
        st = loop.stats()
        snap = self.timer.snapshot()
        if self.log is not None and self.k % 1000 == 0:
            self.log.write("/timing", t, {"t": t, "stages": snap, "achieved_rate": st.achieved_rate,
                                          "overruns": st.overruns, "skipped": st.skipped})
        if self.status:
            line = status_line(self.mode.name, st.achieved_rate, st.overruns, snap, out.neighbours,
                               out.fused if out.has_state else None)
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
        self.watchdog.start()
        try:
            self.stats = self.loop.run(duration=duration, stop_event=self.stop_event)
        except BaseException as exc:
            self.crashed = exc
            raise
        finally:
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
        wd = getattr(self, "watchdog", None)
        if wd is not None:
            wd.close()
        try:
            self._close_log()
        finally:
            self.close_devices()

    def _close_log(self) -> None:
        if self.log is not None:
            st = self.stats
            counters = {"bad_packets": self.node.bad_packets, "codec": self.codec.counters.as_dict(),
                        "loop": None if st is None else {"ticks": st.ticks, "overruns": st.overruns,
                                                         "skipped": st.skipped, "achieved_rate": st.achieved_rate},
                        "failsafe_transitions": self.supervisor.failsafe.transition_count,
                        "pf_resamples": self.core.pf.resamples}
            self.summary = self.logger.summary(self.clock.now(), self.sc.source, counters)
            log, self.log = self.log, None
            log.close()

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


def run_robot(rc: RobotConfig, *, log_path=None, duration=None, realtime=False, cpus=None, status=True) -> dict:
    """The body of ``qbot run``: signals, open, loop, close. Returns the summary."""
    rt = RobotRuntime(rc, log_path=log_path, status=status)
    previous = {}

    def stop(*_):
        rt.stop_event.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, stop)
    previous[signal.SIGUSR1] = signal.signal(signal.SIGUSR1, lambda *_: rt.restart.set())
    try:
        rt.open()
        try:
            rt.run(duration=duration, realtime=realtime, cpus=cpus)
        finally:
            rt.close()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    st = rt.stats
    return {"robot": rt.id, "ticks": st.ticks if st else 0, "achieved_rate": st.achieved_rate if st else 0.0,
            "overruns": st.overruns if st else 0, "summary": getattr(rt, "summary", None),
            "log": str(log_path) if log_path else None, "when": time.strftime("%Y-%m-%d %H:%M:%S")}
