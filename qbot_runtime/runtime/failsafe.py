"""The failsafe state machine and the control-loop watchdog (docs/design.md section 7).

:class:`Failsafe` is a pure function of what the loop saw and the clock: each tick the
caller builds an :class:`Observation` (pose age and tracking flag, position, arena, signal
age, whether every number of the command and the state is finite, whether the operator asked
for a restart) and :meth:`Failsafe.step` returns a :class:`Decision`: the mode, its cause and
the :class:`Transition` if the mode changed. No I/O, no clock of its own, no threads, so
every rule is tested with made-up times.

Modes
-----
``RUN``
    normal operation: the controller's torques go to the base.
``HOLD``
    the wheels are braked to rest at ``hold_decel`` (1.5 m/s^2) and held at zero
    (:meth:`MotorBase.brake`) while the cause lasts; RUN again when it clears, the set-point
    integrating on from the braked speed. (Until round 3 a HOLD applied u = 0, which keeps
    the velocity: a robot that lost its radio or its sensor coasted on blind for a metre.)
``STOP``
    the wheels are commanded to zero (:meth:`MotorBase.stop`). Absorbing: only an explicit
    operator restart leaves it, and only when nothing is wrong any more.

Rules (checked every tick, first matching row wins)
---------------------------------------------------
======================================================  ======  =====================
condition                                               mode    cause
======================================================  ======  =====================
``finite`` false, or NaN/inf in a position or an age    STOP    ``non_finite``
the station's STOP command (an e-stop)                  STOP    ``station_stop``
the previous tick was ``watchdog_timeout`` (0.2 s) ago,  STOP    ``loop_stall``
or the guard or the watchdog stopped the wheels
position outside the arena grown by geofence_margin     STOP    ``geofence``
no valid pose for ``mocap_timeout`` (0.5 s)             STOP    ``mocap_timeout``
the base's link failed (reopening)                      STOP    ``base_lost``
base feedback silent for ``base_timeout`` (0.5 s)       STOP    ``base_timeout``
the trial log cannot be written (``log_error``)         HOLD    ``log_error``
the mocap driver failed (reopening)                     HOLD    ``mocap_lost``
``pose_rejects`` (3) implausible poses in a row         HOLD    ``mocap_implausible``
(:mod:`~qbot_runtime.runtime.pose_gate`)
pose older than ``mocap_stale`` (0.05 s)                HOLD    ``mocap_stale``
newest mocap frame has tracking invalid                 HOLD    ``tracking_invalid``
no valid pose yet since start                           HOLD    ``no_pose``
the signal sensor failed (reopening)                    HOLD    ``sensor_lost``
no signal sample for ``signal_timeout`` (1 s)           HOLD    ``signal_timeout``
the radio failed (reopening)                            HOLD    ``radio_lost``
no station heartbeat for ``station_timeout`` (1 s)      HOLD    ``station_lost``
(``station_lost: stop``: a STOP)
the station's HOLD command, until its RESTART           HOLD    ``station_hold``
none of the above                                       RUN     (none)
======================================================  ======  =====================

``loop_stall``: the process was frozen or starved for as long as the guard process and the
watchdog take to stop the wheels (the tick gap, or either of them reporting a stop: the
guard counts from the last set-point, which can be a few ms older than the last tick); it
does not drive off again by itself, the operator restarts it (which also re-arms the guard's
latch). It holds on the one tick that saw it, so a restart is not refused for it.

``station_stop`` holds on the tick the command is carried out (the STOP latches, like
``loop_stall``); ``station_hold`` and ``station_lost`` hold as long as the station's hold or
its silence lasts (only in a station-run trial, once started: see
:mod:`qbot_runtime.runtime.station_link`).

``log_error`` is a STOP cause with ``log_error: stop`` and no cause at all with
``log_error: run`` (the robot runs on unlogged; the status line and exit status still say
so). A lost mocap has no pose, so it reaches ``mocap_timeout`` (STOP) like a silent one.
Base feedback is judged only once the base has reported once (a base without encoders is
never "silent").

- HOLD starts at once (the first tick a HOLD condition holds) and returns to RUN (cause
  ``cleared``) on the first tick none holds. A HOLD that lasts ``hold_timeout`` (3 s) becomes
  a STOP (cause ``hold_timeout``): a HOLD that never clears (a sensor that does not come
  back, a log that cannot be written) ends latched, for the operator to look at. Waiting for
  the first pose is exempt.
- "No valid pose for mocap_timeout" is measured two ways and the larger wins: the pose age
  itself, and how long the mocap has been continuously stale or invalid. So a caller whose
  ``pose_age`` counts from the newest frame, valid or not, still reaches STOP when tracking
  stays invalid.
- Before the first valid pose the robot has no state and is not moving under our control,
  so ``no_pose`` holds and never escalates to STOP (the mocap may come up late). Once a
  pose has been seen, ``pose_age=None`` counts as an infinitely old pose.
- A signal age of None (no sample yet) counts from the first observation.
- STOP keeps the cause that entered it. ``restart_requested`` in STOP returns to RUN (cause
  ``restart``) only if no row above matches on that tick, HOLD rows included; otherwise the
  restart is refused and counted (:attr:`Failsafe.refused_restarts`). A restart request
  outside STOP is ignored.
- ``start_mode: stop`` starts in STOP (cause ``start``): the robot moves only after the
  operator's first restart (arming).

Why the default timeouts: a 120 Hz OptiTrack stream gives a frame every 8.3 ms; 50 ms is
six frames lost in a row, beyond the jitter of a healthy stream, so the pose is no longer
trusted for new acceleration. 0.5 s is the wheel stop of docs/design.md section 7. A missing signal sample only
makes the particle filter skip its update and keep its estimate, so short gaps are harmless;
one second (a thousand samples at 1 kHz, ten at a slow 10 Hz sensor) without any reading
means the sensor is gone rather than late, and the robot should stop chasing an estimate
that can no longer improve. It holds rather than stops: its pose is still known and the
sensor may come back.

:func:`command_for` is the last gate before the motors: it returns None (call
``base.stop()``) in STOP and for any non-finite torque, so a NaN can never reach a base.

:class:`Watchdog` is independent of all this: a daemon thread that calls ``on_stall``
(e.g. ``base.stop``) once when the loop has not called :meth:`Watchdog.kick` for
``watchdog_timeout`` (0.2 s), checking every ``poll`` seconds (default timeout / 4), so the
stall is acted on within ``timeout + poll`` plus scheduling delay. A later kick re-arms it.
"""

from __future__ import annotations

import collections
import enum
import math
import threading
from dataclasses import dataclass
from typing import Callable, Iterable

from qbot_runtime.clocks import MonotonicClock
from qbot_runtime.ports import Clock
from qbot_runtime.config.scenario import FailsafeConfig  # noqa: F401 - the section, re-exported


class Mode(enum.Enum):
    """What the motors are allowed to do."""

    RUN = "run"
    HOLD = "hold"
    STOP = "stop"


class Cause(str, enum.Enum):
    """Why a mode was entered (the string value is what logs and status lines show)."""

    NON_FINITE = "non_finite"
    STATION_STOP = "station_stop"  #: the station's STOP command
    LOOP_STALL = "loop_stall"
    GEOFENCE = "geofence"
    MOCAP_TIMEOUT = "mocap_timeout"
    BASE_LOST = "base_lost"
    BASE_TIMEOUT = "base_timeout"
    LOG_ERROR = "log_error"
    MOCAP_LOST = "mocap_lost"
    MOCAP_IMPLAUSIBLE = "mocap_implausible"  #: failsafe.pose_rejects poses in a row refused by the pose gate
    MOCAP_STALE = "mocap_stale"
    TRACKING_INVALID = "tracking_invalid"
    NO_POSE = "no_pose"
    SENSOR_LOST = "sensor_lost"
    SIGNAL_TIMEOUT = "signal_timeout"
    RADIO_LOST = "radio_lost"
    STATION_LOST = "station_lost"  #: no heartbeat from the station for failsafe.station_timeout
    STATION_HOLD = "station_hold"  #: the station's HOLD command
    HOLD_TIMEOUT = "hold_timeout"  #: a HOLD lasted failsafe.hold_timeout
    CLEARED = "cleared"  #: HOLD -> RUN
    RESTART = "restart"  #: STOP -> RUN by the operator
    START = "start"  #: STOP at start (start_mode: stop)

    def __str__(self) -> str:
        return self.value


STOP_CAUSES = frozenset({Cause.NON_FINITE, Cause.STATION_STOP, Cause.LOOP_STALL, Cause.GEOFENCE, Cause.MOCAP_TIMEOUT,
                         Cause.BASE_LOST, Cause.BASE_TIMEOUT})
HOLD_CAUSES = frozenset({Cause.MOCAP_LOST, Cause.MOCAP_IMPLAUSIBLE, Cause.MOCAP_STALE, Cause.TRACKING_INVALID, Cause.NO_POSE,
                         Cause.SENSOR_LOST, Cause.SIGNAL_TIMEOUT, Cause.RADIO_LOST, Cause.STATION_LOST,
                         Cause.STATION_HOLD})
#: the device kinds of Observation.lost and the cause each one's loss raises
LOST_CAUSES = {"mocap": Cause.MOCAP_LOST, "sensor": Cause.SENSOR_LOST, "radio": Cause.RADIO_LOST,
               "base": Cause.BASE_LOST}
_RANK = {c: i for i, c in enumerate(Cause)}  # the order of the rule table


@dataclass(frozen=True)
class Observation:
    """What the loop saw on one tick.

    Attributes
    ----------
    t
        the loop's time of the tick, s.
    pose_age
        seconds since the newest valid pose was measured; None if there has been none.
    signal_age
        seconds since the newest signal sample; None if there has been none.
    pose_valid
        the tracking-valid flag of the newest mocap frame.
    position
        the robot's planar position ``(x, y)`` from the newest pose, or None.
    arena
        ``(x_min, x_max, y_min, y_max)`` of the search area, or None for no geofence.
    finite
        every number of the command and the state is finite (see :func:`all_finite`).
    restart_requested
        the operator asked to leave STOP on this tick.
    base_feedback_age
        seconds since the base last reported its wheels; None if it never has.
    lost
        the device kinds (``"mocap"``, ``"sensor"``, ``"radio"``, ``"base"``) that failed and
        are being reopened.
    log_ok
        False once the trial log could not be written.
    tick_gap
        seconds since the previous tick (None on the first).
    stalled
        the guard process or the watchdog thread stopped the wheels since the last tick.
    station_stop
        the station's STOP command is carried out on this tick.
    station_hold
        the station's HOLD command is in force.
    station_lost
        the station has not been heard for ``station_timeout`` (a started, station-run trial).
    pose_rejects
        implausible poses in a row the pose gate refused since the last accepted one.
    """

    t: float
    pose_age: float | None
    signal_age: float | None
    pose_valid: bool = True
    position: tuple[float, float] | None = None
    arena: tuple[float, float, float, float] | None = None
    finite: bool = True
    restart_requested: bool = False
    base_feedback_age: float | None = None
    lost: frozenset = frozenset()
    log_ok: bool = True
    tick_gap: float | None = None
    stalled: bool = False
    station_stop: bool = False
    station_hold: bool = False
    station_lost: bool = False
    pose_rejects: int = 0


@dataclass(frozen=True)
class Transition:
    """A change of mode."""

    t: float
    from_mode: Mode
    to_mode: Mode
    cause: Cause


@dataclass(frozen=True)
class Decision:
    """The result of one :meth:`Failsafe.step`.

    ``cause`` is the reason for the current mode (None in RUN; the latched cause in STOP);
    ``active`` every condition that holds on this tick, in the order of the rule table.
    """

    mode: Mode
    cause: Cause | None
    transition: Transition | None
    active: tuple[Cause, ...] = ()


def all_finite(*values: float | Iterable[float] | None) -> bool:
    """True when every number given (scalars or iterables of them; None is skipped) is finite."""
    for v in values:
        if v is None:
            continue
        if isinstance(v, (int, float)):
            if not math.isfinite(v):
                return False
            continue
        for x in v:
            if not math.isfinite(x):
                return False
    return True


def command_for(mode: Mode, tau: tuple[float, float] | None,
                limit: float | None = None) -> tuple[float, float] | None:
    """The wheel torques to send, or None when the caller must call ``base.stop()``.

    Parameters
    ----------
    mode
        the failsafe's mode; STOP always gives None.
    tau
        the controller's ``(tau_left, tau_right)``; None when the controller has no state
        (and in HOLD, whose brake takes no torques).
    limit
        if given, each torque is clamped to ``[-limit, limit]`` N m.

    Returns
    -------
    tuple or None
        two finite floats, or None: in STOP, without ``tau``, or if a torque is NaN or inf.
    """
    if mode is Mode.STOP or tau is None:
        return None
    try:
        left, right = (float(v) for v in tau)
    except (TypeError, ValueError):
        return None
    if not (math.isfinite(left) and math.isfinite(right)):
        return None
    if limit is not None:
        if not (math.isfinite(limit) and limit > 0.0):
            return None
        left = min(max(left, -limit), limit)
        right = min(max(right, -limit), limit)
    return left, right


class Failsafe:
    """The RUN / HOLD / STOP state machine; see the module docstring for the rules.

    Parameters
    ----------
    cfg
        the ``failsafe`` section.
    history
        how many transitions :attr:`transitions` keeps (the oldest are dropped;
        :attr:`transition_count` counts them all).
    """

    def __init__(self, cfg: FailsafeConfig | None = None, history: int = 1000):
        self.cfg = cfg if cfg is not None else FailsafeConfig()
        if self.cfg.start_mode == "stop":
            self._mode, self._stop_cause = Mode.STOP, Cause.START
        else:
            self._mode, self._stop_cause = Mode.RUN, None
        self._transitions: collections.deque[Transition] = collections.deque(maxlen=history)
        self.transition_count = 0
        self.refused_restarts = 0
        self._t_first: float | None = None
        self._pose_seen = False
        self._mocap_bad_since: float | None = None
        self._stop_causes = (STOP_CAUSES | ({Cause.LOG_ERROR} if self.cfg.log_error == "stop" else set())
                             | ({Cause.STATION_LOST} if self.cfg.station_lost == "stop" else set()))
        self._hold_since: float | None = None

    @property
    def mode(self) -> Mode:
        return self._mode

    @property
    def transitions(self) -> list[Transition]:
        """The kept transitions, oldest first."""
        return list(self._transitions)

    def active_causes(self, obs: Observation) -> tuple[Cause, ...]:
        """Every rule that matches ``obs``, in table order (updates the mocap timer)."""
        cfg = self.cfg
        if self._t_first is None:
            self._t_first = obs.t
        causes: list[Cause] = []

        numbers = [obs.t]
        if obs.pose_age is not None:
            numbers.append(obs.pose_age)
        if obs.signal_age is not None:
            numbers.append(obs.signal_age)
        position_ok = obs.position is not None and all_finite(obs.position)
        if not obs.finite or not all_finite(numbers) or (obs.position is not None and not position_ok):
            causes.append(Cause.NON_FINITE)
        if obs.station_stop:
            causes.append(Cause.STATION_STOP)
        if obs.stalled or (obs.tick_gap is not None and not obs.tick_gap < cfg.watchdog_timeout):
            causes.append(Cause.LOOP_STALL)

        if position_ok and obs.arena is not None:
            x, y = obs.position
            x_min, x_max, y_min, y_max = obs.arena
            m = cfg.geofence_margin
            if not (x_min - m <= x <= x_max + m and y_min - m <= y <= y_max + m):
                causes.append(Cause.GEOFENCE)

        # Mocap: stale / invalid holds at once, and escalates to STOP after mocap_timeout.
        age = obs.pose_age
        if age is None and self._pose_seen:
            age = math.inf
        if age is None:
            self._mocap_bad_since = None
            causes.append(Cause.NO_POSE)
        else:
            self._pose_seen = True
            stale = not age <= cfg.mocap_stale  # NaN counts as stale
            if stale or not obs.pose_valid:
                if self._mocap_bad_since is None:
                    self._mocap_bad_since = obs.t
                bad_for = max(age, obs.t - self._mocap_bad_since)
                if not bad_for < cfg.mocap_timeout:
                    causes.append(Cause.MOCAP_TIMEOUT)
                causes.append(Cause.MOCAP_STALE if stale else Cause.TRACKING_INVALID)
            else:
                self._mocap_bad_since = None

        signal_age = obs.signal_age if obs.signal_age is not None else obs.t - self._t_first
        if not signal_age < cfg.signal_timeout:
            causes.append(Cause.SIGNAL_TIMEOUT)

        if obs.pose_rejects >= cfg.pose_rejects:
            causes.append(Cause.MOCAP_IMPLAUSIBLE)
        for kind in obs.lost:
            causes.append(LOST_CAUSES[kind])
        if obs.base_feedback_age is not None and not obs.base_feedback_age < cfg.base_timeout:
            causes.append(Cause.BASE_TIMEOUT)  # NaN counts as silent
        if not obs.log_ok and cfg.log_error != "run":
            causes.append(Cause.LOG_ERROR)
        if obs.station_lost:
            causes.append(Cause.STATION_LOST)
        if obs.station_hold:
            causes.append(Cause.STATION_HOLD)

        return tuple(sorted(set(causes), key=_RANK.__getitem__))

    def step(self, obs: Observation) -> Decision:
        """Advance the machine by one tick; see the module docstring for the rules."""
        active = self.active_causes(obs)
        stop = [c for c in active if c in self._stop_causes]
        old = self._mode
        new, why = old, None
        if old is Mode.STOP:
            if obs.restart_requested:
                if active:
                    self.refused_restarts += 1
                else:
                    new, why = Mode.RUN, Cause.RESTART
        elif stop:
            new, why = Mode.STOP, stop[0]
        elif active:
            new, why = Mode.HOLD, active[0]
            # a HOLD that does not clear ends latched
            if active != (Cause.NO_POSE,):
                if self._hold_since is None:
                    self._hold_since = obs.t
                if not obs.t - self._hold_since < self.cfg.hold_timeout:
                    new, why = Mode.STOP, Cause.HOLD_TIMEOUT
        else:
            new, why = Mode.RUN, Cause.CLEARED
        if new is not Mode.HOLD:
            self._hold_since = None

        transition = None
        if new is not old:
            transition = Transition(obs.t, old, new, why)
            self._transitions.append(transition)
            self.transition_count += 1
            self._mode = new
            self._stop_cause = why if new is Mode.STOP else None

        if new is Mode.STOP:
            cause = self._stop_cause
        elif new is Mode.HOLD:
            cause = active[0]
        else:
            cause = None
        return Decision(new, cause, transition, active)


class Watchdog:
    """Calls ``on_stall`` once when :meth:`kick` has not been called for ``timeout`` seconds.

    Parameters
    ----------
    timeout
        seconds without a kick that count as a stall.
    on_stall
        called from the watchdog thread, once per stall (e.g. ``base.stop``). An exception
        from it is counted in :attr:`errors` and does not stop the watchdog.
    clock
        the clock kicks and stalls are measured on; a :class:`~qbot_runtime.clocks.MonotonicClock`
        when None.
    poll
        seconds between two checks of the thread (default ``timeout / 4``).

    The timer starts at :meth:`start` (or at the last kick). :meth:`check` runs one check in
    the caller's thread, which is how a test with a fake clock drives it without the thread.
    """

    def __init__(self, timeout: float, on_stall: Callable[[], None], clock: Clock | None = None,
                 poll: float | None = None):
        if not (timeout > 0 and math.isfinite(timeout)):
            raise ValueError(f"timeout must be > 0, got {timeout!r}")
        if clock is None:
            clock = MonotonicClock()
        self.timeout = float(timeout)
        self.poll = float(poll) if poll is not None else self.timeout / 4.0
        if not self.poll > 0:
            raise ValueError(f"poll must be > 0, got {poll!r}")
        self.on_stall = on_stall
        self.clock = clock
        self.stalls = 0  #: stalls seen (calls of on_stall)
        self.errors = 0  #: calls of on_stall that raised
        self.last_error: str | None = None
        self.kicks = 0
        self.checks = 0  #: checks done (by the thread or by :meth:`check`)
        self._lock = threading.Lock()
        self._last_kick = clock.now()
        self._fired = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @classmethod
    def from_config(cls, cfg: FailsafeConfig, on_stall: Callable[[], None],
                    clock: Clock | None = None) -> "Watchdog":
        """A watchdog with ``cfg.watchdog_timeout``."""
        return cls(cfg.watchdog_timeout, on_stall, clock)

    @property
    def stalled(self) -> bool:
        """True between a stall and the next kick."""
        return self._fired

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def kick(self) -> None:
        """The loop is alive: restart the timer and re-arm after a stall. Cheap, never blocks long."""
        now = self.clock.now()
        with self._lock:
            self._last_kick = now
            self._fired = False
            self.kicks += 1

    def check(self) -> bool:
        """One check: call ``on_stall`` if the timeout passed since the last kick and it has
        not been called for this stall yet. Returns whether it was called now."""
        now = self.clock.now()
        with self._lock:
            self.checks += 1
            if self._fired or now - self._last_kick < self.timeout:
                return False
            self._fired = True
            self.stalls += 1
        try:
            self.on_stall()
        except Exception as exc:  # the watchdog must outlive a failing stop()
            self.errors += 1
            self.last_error = f"{type(exc).__name__}: {exc}"
        return True

    def start(self) -> "Watchdog":
        """Start the timer and the daemon thread (a no-op if it runs)."""
        if self.running:
            return self
        if self._stop.is_set():
            raise RuntimeError("a closed watchdog cannot be restarted")
        with self._lock:
            self._last_kick = self.clock.now()
            self._fired = False
        self._thread = threading.Thread(target=self._run, name="qbot-watchdog", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.wait(self.poll):
            self.check()

    def close(self) -> None:
        """Stop the thread; idempotent (and safe to call from ``on_stall``)."""
        self._stop.set()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join()

    def __enter__(self) -> "Watchdog":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()
