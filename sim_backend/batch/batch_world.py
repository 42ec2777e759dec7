"""The fast in-process SIL: the lock-step world of :mod:`sim_backend.inprocess.world` with the team in arrays.

:class:`BatchWorld` runs the same algorithm as :class:`~sim_backend.inprocess.world.World` (one
:class:`~qbot_runtime.algorithm.robot.RobotCore` per robot behind simulated devices and signed MAVLink
packets) but keeps every robot's state in arrays over robots and advances all robots with a
fixed handful of compiled kernels per tick (:mod:`sim_backend.batch.batch_kernels`), so the cost of
a tick is linear in robots x particles with a small fixed overhead.

State
-----
==================  ==========================================================================
``body``            (n, 5) centre x, y, heading, nu, omega of eq. (1); ``tau`` (n, 2) wheel torques
``P``               (n, 2, N) particles (x row, y row per robot), ``log_w`` (n, N) log-weights
``have, rpos, ...`` (n, n) what robot r last received from robot s: position, velocity,
                    estimate (as decoded), sequence number, receive time, losses
``lx, lv``          (n, 2) the virtual leader of each informed robot
``xhat, vhat, ...`` (n, 2) the trigger's last broadcast state, leader and y_i, z_i
``m_norm``          (n,) ||M|| of (17) on each robot's view of the graph
==================  ==========================================================================

One tick at t = k dt (the order of ``RobotCore.step``)::

    deliveries due now -> neighbour tables      packets sent D ticks ago, D = max(1, latency/dt)
    bodies -> poses, encoders -> x_i, v_i       (3), (4)
    sensor readings; particle filters           (11)-(14), one fused row per robot, the rows
                                                shared over the cores (sim_backend.batch.row_threads)
    linked sets, fusion, leaders                (15), (32), (8)
    ||M|| of the views that changed             cached by adjacency pattern
    triggers, packets, consensus, torques       (16), (17), (35), (5)-(7)
    packets -> receivers within range           (loss drawn from the channel's generator)
    bodies advance by dt                        (1)

Packets carry what :class:`~qbot_runtime.comm.mavlink_codec.MavlinkCodec` carries: positions and
estimates rounded to float32, velocities to whole mm/s (int16); a packet that could not be
encoded (non-finite, or a velocity beyond int16) is not sent, as in World.

Randomness
----------
The seed is spread exactly as World spreads it (``SeedSequence(seed).spawn(3 n + 2)``: robot
k's particle filter, mocap and sensor generators, then the channel's), and each generator is
used for the same draws in the same order as World uses it. With ``noise_streams="per_robot"``
(the default) the rand term of (11) is drawn row by row from each robot's own generator, so a
BatchWorld run repeats World's run number for number: uniform draws are made inside the
compiled row kernel from the generator's own state (:func:`qbot_runtime.algorithm.vmath.fill_uniform`:
a PCG64 stepped inline, others called through their ``next_double``), gaussian ones by numpy row by row.
Which thread computes a row changes no draw and no number. ``noise_streams="batch"`` draws
the whole (n, N) block in one call from one extra generator, an SFC64 (about 1.5 ns a
double): reproducible, but a different run from World's.
Resampling and roughening draw from the robot's own generator. With
``particle_filter.draws: counter`` each robot's counter stream (keyed from its generator after
its prior, as ParticleFilter keys it) gives the rand term of (11) inside the row kernel and
the roughening's gaussians, draw for draw as World's filters take them (the batch noise
stream is then not used).

Equivalence with World
----------------------
The kernels repeat World's floating-point operations in World's order, with the same libm
functions, and the particle filters inline the very row code of World's filters
(:func:`qbot_runtime.algorithm.pf_kernels.weigh_row`, same compile flags), so runs agree bit for bit. What
can separate them is ``math.hypot``: Python's own algorithm (trigger, range tests) and libm's
``hypot`` (used here) differ by one ulp in about 0.6 % of the calls; that changes a decision
only when a threshold comparison (g_i > 0, a distance against the range) falls within an ulp,
after which the runs are different samples of the same process.

Supported scenarios
-------------------
Mocap at least at the control rate without noise, latency or drops; ``estimator.mode:
direct``; signal sensor at least at the control rate; radio latency a whole number of ticks.
:func:`supports` says whether a scenario qualifies; :class:`BatchWorld` raises
:class:`~qbot_runtime.errors.ConfigError` naming the first key that does not, so a caller
can fall back to World.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np

from qbot_runtime.config.scenario import Scenario
from qbot_runtime.errors import ConfigError
from qbot_runtime.algorithm.event_trigger import communication_frequency
from qbot_runtime.algorithm.graph import RecentCache, spectral_norm
from qbot_runtime.algorithm.counter_stream import new_key
from qbot_runtime.algorithm.pf_kernels import (cloud_spread, counter_normals_into, gather, jitter, reseed_indexes,
                                               resample_systematic)
from qbot_runtime.algorithm.resampling import RESAMPLERS
from qbot_runtime.algorithm.signal_model import SignalModel
from qbot_runtime.algorithm.vmath import draw_source

from sim_backend.batch import batch_kernels as K
from sim_backend.batch.row_threads import RowThreads, ThreadChoice
from sim_backend.batch.row_threads import available_cores as n_cores
from sim_backend.dynamics import QbotBody
from sim_backend.results import RunResult, record_run

_RATE_EPS = 1e-9
_SENSOR_BLOCK = 1024  #: sensor noise is drawn this many ticks ahead (a generator used only by it)


_defaults = threading.local()


#: bytes of view patterns each of the ||M|| caches keeps (graph.RecentCache)
M_CACHE_BYTES = 64 << 20

def set_default_threads(threads: int | None) -> None:
    """Threads of every BatchWorld this thread makes without ``threads=`` (None: all cores).

    Process pools and cluster workers running one simulation per job set 1, so jobs do not
    fight over cores. The setting is per thread: a cluster worker's threads each set theirs,
    and a client process running an in-process cluster keeps its own.
    """
    if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int) or threads < 1):
        raise ValueError(f"threads must be an integer >= 1 or None, got {threads!r}")
    _defaults.threads = threads


def _unsupported(sc: Scenario) -> tuple[str, str] | None:
    """(key, reason) of the first setting BatchWorld does not model, or None."""
    dt = sc.sim.dt
    if sc.estimator.mode != "direct":
        return "estimator.mode", f"{sc.estimator.mode!r} is not supported by the batch world (only 'direct')"
    if sc.mocap.rate * dt < 1.0 - _RATE_EPS:
        return "mocap.rate", f"{sc.mocap.rate} Hz is below the control rate {1.0 / dt:g} Hz"
    for name in ("noise_position", "noise_yaw", "latency", "drop_probability"):
        if getattr(sc.mocap, name) != 0:
            return f"mocap.{name}", "must be 0 for the batch world (a perfect pose every tick)"
    if sc.sensor.rate * dt < 1.0 - _RATE_EPS:
        return "sensor.rate", f"{sc.sensor.rate} Hz is below the control rate {1.0 / dt:g} Hz"
    ticks = sc.radio.latency / dt
    if abs(ticks - round(ticks)) > 1e-6:
        return "radio.latency", f"{sc.radio.latency} s is not a whole number of ticks of {dt} s"
    if sc.failsafe.start_mode != "run":
        return "failsafe.start_mode", "the batch world runs no failsafe: the robots start in RUN"
    if sc.radio.rx_budget is not None and sc.radio.rx_budget < len(sc.robots) - 1:
        return "radio.rx_budget", (f"{sc.radio.rx_budget} frames a tick can drop frames of a team of "
                                   f"{len(sc.robots)}; the batch world delivers every one")
    return None


def supports(scenario: Scenario) -> tuple[bool, str]:
    """Whether :class:`BatchWorld` can run ``scenario``; the reason when it cannot."""
    bad = _unsupported(scenario)
    if bad is None:
        return True, ""
    return False, f"{bad[0]}: {bad[1]}"


class BatchWorld:
    """The simulated team of a scenario in arrays, stepped by compiled kernels.

    Parameters
    ----------
    scenario
        a validated scenario that :func:`supports` accepts.
    seed
        the run's seed; spread over the generators exactly as World spreads it.
    noise_streams
        ``"per_robot"`` (World's draws, the default) or ``"batch"`` (one generator for the
        whole (n, N) block of (11)'s noise; see the module docstring).
    threads
        threads the particle filters' rows are shared over (the caller's included);
        ``None``: :func:`set_default_threads`'s, else every core this process may use (at
        most one per robot). The numbers do not depend on it.

    Raises
    ------
    ConfigError
        the scenario uses a setting the batch world does not model (the key is named).
    """

    def __init__(self, scenario: Scenario, seed: int, noise_streams: str = "per_robot",
                 threads: int | None = None):
        bad = _unsupported(scenario)
        if bad is not None:
            raise ConfigError(bad[1], key=bad[0])
        if noise_streams not in ("per_robot", "batch"):
            raise ConfigError(f"must be 'per_robot' or 'batch', got {noise_streams!r}", key="noise_streams")
        sc = self.sc = scenario
        self.seed = seed
        self.noise_streams = noise_streams
        if threads is None:
            threads = getattr(_defaults, "threads", None) or min(n_cores(), len(sc.robots))
        self.threads = threads
        n = self.n = len(sc.robots)
        N = self.N = sc.particle_filter.particles
        self.dt = sc.sim.dt
        self.ids = [r.id for r in sc.robots]
        seqs = np.random.SeedSequence(seed).spawn(3 * n + 2)
        self.pf_rngs = [np.random.default_rng(seqs[3 * k]) for k in range(n)]
        self.sensor_rngs = [np.random.default_rng(seqs[3 * k + 2]) for k in range(n)]
        self.channel_rng = np.random.default_rng(seqs[3 * n])
        # batch noise: SFC64, about 1.5 ns a double against PCG64's 2.3 (measured)
        self.batch_rng = (np.random.Generator(np.random.SFC64(np.random.SeedSequence(seed).spawn(3 * n + 3)[-1]))
                          if noise_streams == "batch" else None)

        m = sc.robot_model
        prm = np.zeros(K.N_PARAMS)
        prm[K.P_DT], prm[K.P_L], prm[K.P_MASS], prm[K.P_J] = self.dt, m.hand_offset, m.mass, m.inertia
        prm[K.P_WR], prm[K.P_AXLE], prm[K.P_JW] = m.wheel_radius, m.axle_length, m.wheel_inertia
        prm[K.P_VMAX], prm[K.P_OMAX], prm[K.P_TMAX] = m.v_max, m.omega_max, m.wheel_torque_max
        prm[K.P_ALPHA], prm[K.P_BETA] = sc.consensus.alpha, sc.consensus.beta
        prm[K.P_GAMMA] = sc.trigger.gamma
        prm[K.P_FLOOR] = sc.trigger.floor if sc.trigger.rule in ("floor", "dynamic") else 0.0
        prm[K.P_DYNAMIC] = 1.0 if sc.trigger.rule == "dynamic" else 0.0
        prm[K.P_THETA], prm[K.P_DECAY] = sc.trigger.theta, sc.trigger.decay
        prm[K.P_LINEAR] = 1.0 if sc.trigger.hold == "linear" else 0.0
        prm[K.P_HORIZON] = sc.trigger.horizon
        prm[K.P_OWN_NOW] = 1.0 if sc.consensus.own_state == "current" else 0.0
        prm[K.P_BY_SPREAD] = 1.0 if sc.fusion.weights == "spread" else 0.0
        prm[K.P_MIN_SPREAD] = sc.fusion.min_spread
        prm[K.P_GATE] = sc.fusion.gate
        prm[K.P_MIN_INT], prm[K.P_HEART] = sc.trigger.min_interval, sc.trigger.heartbeat
        prm[K.P_UMAX] = sc.consensus.u_max
        prm[K.P_GAIN] = sc.leader.step / self.dt if sc.leader.step_reading == "per_sample" else sc.leader.step
        prm[K.P_LVMAX], prm[K.P_RANGE] = sc.leader.v_max, sc.radio.range
        prm[K.P_TIMEOUT] = sc.radio.neighbour_timeout
        self.prm = prm

        # robots: bodies, formation, who hosts the leader, neighbour order (by id, as the table)
        self.body = np.empty((n, 5))
        for i, r in enumerate(sc.robots):
            b = QbotBody.from_hand(r.position, r.velocity, r.heading, m)
            self.body[i] = (b.x, b.y, b.theta, b.nu, b.omega)
        self.tau = np.zeros((n, 2))
        self.offsets = np.array([r.offset for r in sc.robots], float).reshape(n, 2)
        self.leader_offset = np.asarray(sc.leader.offset, float)
        self.informed = np.array([sc.informed(r.id) for r in sc.robots], bool)
        self.order = np.argsort(np.asarray(self.ids), kind="stable").astype(np.int64)
        self.include_self = bool(sc.fusion.include_self)
        self.share_own = sc.fusion.share == "own"

        # estimate of this tick
        self.state = np.zeros((n, 3))
        self.hand = np.zeros((n, 2))
        self.hand_velocity = np.zeros((n, 2))

        # particle filters: the uniform prior drawn from each robot's generator, as World
        pfc = sc.particle_filter
        self.lo = np.array([sc.arena.x_min, sc.arena.y_min])
        self.hi = np.array([sc.arena.x_max, sc.arena.y_max])
        self.P = np.empty((n, 2, N))
        self.log_w = np.zeros((n, N))
        self.weights = np.empty((n, N))
        self.noise = np.zeros((n, N))
        self.estimate = np.empty((n, 2))
        self.spread = np.empty(n)  # each cloud's spread, m (ParticleFilter.spread)
        self.fused_spread = np.zeros(n)  # the spread of each fused estimate (fusion.fuse_by_spread)
        self.left_out = np.zeros(n, np.int64)  # ticks in a row the team's fusion left the own estimate out
        self.pf_reseeds = np.zeros(n, np.int64)
        for i in range(n):
            self._reset_pf(i)
        # draws 'counter': each robot's counter stream, keyed from its generator after the
        # prior (ParticleFilter's order), and the index of its next draw
        self.counted = pfc.draws == "counter"
        self._stream_keys = np.array([new_key(rng) if self.counted else 0 for rng in self.pf_rngs], np.uint64)
        self._drawn = np.zeros(n, np.uint64)
        self.model = SignalModel.from_config(sc.field)
        self.source = np.asarray(sc.source, float)
        self.R = pfc.noise_variance
        self._resample = RESAMPLERS[pfc.resampler]
        self._rough = pfc.roughening / math.sqrt(N)
        self._cloud = np.empty((2, N))  # a resample's gathered cloud
        self._z = np.empty((N, 2))  # roughening draws, (N, 2) as ParticleFilter draws them
        self._sums = np.empty((n, 5))
        self._d2 = np.empty(n)
        self._readings = np.empty(n)
        addresses = np.array([draw_source(rng) for rng in self.pf_rngs], np.uint64).reshape(n, 2)
        self._draw_fn = addresses[:, 0].copy()  #: each robot's generator, drawn from in the kernel
        self._draw_state = addresses[:, 1].copy()
        self._noise_scale = 0.0 if pfc.predict_noise == "none" else math.sqrt(self.R)
        self._draw_in_kernel = pfc.predict_noise == "uniform" and self.batch_rng is None and not self.counted
        self._counted_in_kernel = pfc.predict_noise == "uniform" and self.counted
        self._ess_min = pfc.resample_threshold * N
        self._active = np.zeros(n, bool)
        self._code = np.zeros(n, np.int64)
        self._sensor_noise = np.zeros((n, _SENSOR_BLOCK))
        self._sensor_pos = _SENSOR_BLOCK
        self.pf_resamples = np.zeros(n, np.int64)
        self.pf_reinitialisations = np.zeros(n, np.int64)
        self.pf_skipped = np.zeros(n, np.int64)
        # (11)-(14) of every robot per tick, the rows shared by this thread and threads - 1 helpers
        mdl = self.model
        self._rows = RowThreads(K.pf_rows, (
            self.P, self.hand, self.noise, bool(self._draw_in_kernel), self._draw_fn, self._draw_state,
            float(self._noise_scale), self._readings, self._active, float(mdl.offset),
            float(mdl._half_slope), float(mdl._min_d2), 0.5 / self.R, self.log_w, self.weights,
            float(self._ess_min), self._sums, self.estimate, self._code, bool(self._counted_in_kernel),
            self._stream_keys, self._drawn), self.threads, rows=n)
        self.threads = self._rows.threads
        #: keeps the helpers only while they make the ticks faster (threads_used, thread_note)
        self.thread_choice = ThreadChoice(self._rows)

        # neighbour tables: receiver r x sender s
        self.have = np.zeros((n, n), bool)
        self.rpos = np.zeros((n, n, 2))
        self.rvel = np.zeros((n, n, 2))
        self.rest = np.zeros((n, n, 2))
        self.rspread = np.zeros((n, n))  # the spreads heard (QBOT_STATE.spread, m; 0 = not sent)
        self.rseq = np.zeros((n, n), np.int64)
        self.rtime = np.zeros((n, n))
        self.rstate_t = np.zeros((n, n))  # receive time of the stored state (not of duplicates)
        self.lost = np.zeros((n, n), np.int64)
        self.linked = np.zeros((n, n), bool)
        self.table_counts = np.zeros(3, np.int64)  #: expired, duplicates, resyncs

        # fusion, leader, trigger, control
        self.fused = np.zeros((n, 2))
        self.leader_init = np.zeros(n, bool)
        self.lx = np.zeros((n, 2))
        self.lv = np.zeros((n, 2))
        self.xhat = np.zeros((n, 2))
        self.vhat = np.zeros((n, 2))
        self.lhx = np.zeros((n, 2))
        self.lhv = np.zeros((n, 2))
        self.yz = np.zeros((n, 4))
        self.u = np.zeros((n, 2))
        self.dirty = np.ones(n, bool)
        self.started = np.zeros(n, bool)
        self.last_event = np.zeros(n)
        self.eta = np.full(n, float(sc.trigger.eta0))  # the dynamic rule's internal variable
        self.eta_t = np.zeros(n)  # and the time it was last advanced
        self.events = np.zeros(n, np.int64)
        self.samples = 0
        self.g = np.zeros(n)
        self.seq = np.zeros(n, np.int64)
        self.fired = np.zeros(n, bool)
        self.event_ticks: list[list[int]] = [[] for _ in range(n)]  #: each robot's event ticks
        self.sendable = np.zeros(n, bool)

        # ||M|| of each robot's view, recomputed when the view's pattern changes
        self.m_fixed = sc.trigger.m_norm
        self.m_norm = np.full(n, 0.0 if self.m_fixed is None else float(self.m_fixed))
        self.m_linked = np.zeros((n, n), bool)
        self.u_linked = np.zeros((n, n), bool)  #: the linked sets when u was last computed
        self.view_changed = np.ones(n, bool)
        self.view_adj = np.zeros((n, n, n), bool)  #: [r, j, k]: j, k within range as r heard them
        self.view_budget = np.full(n, -1.0)  #: slack of r's view at its last evaluation (receive)
        self.view_moved = np.zeros(n)  #: path of r's view's positions since then
        self._m_cache = RecentCache(M_CACHE_BYTES)  #: M of a view (its bytes) -> ||M||
        self._view_cache = RecentCache(M_CACHE_BYTES)  #: view_keys key -> ||M||
        self._keys = np.zeros((n, (1 + n + n * (n - 1) // 2 + 7) // 8), np.uint8)
        self._view_m = np.zeros((n + 1, n + 1))  #: scratch for one view's M
        self.m_computed = 0  #: spectral norms computed (cache misses)

        # the channel: packets of this tick, and a ring of D slots of packets in flight
        self.delay = max(1, int(round(sc.radio.latency / self.dt)))
        D = self.delay
        self.m_pos = np.zeros((n, 2))
        self.m_vel = np.zeros((n, 2))
        self.m_est = np.zeros((n, 2))
        self.m_spread = np.zeros(n)
        self.m_seq = np.zeros(n, np.int64)
        self.tx_mask = np.zeros((n, n), bool)
        self.pend_mask = np.zeros((D, n, n), bool)
        self.pend_pos = np.zeros((D, n, 2))
        self.pend_vel = np.zeros((D, n, 2))
        self.pend_est = np.zeros((D, n, 2))
        self.pend_spread = np.zeros((D, n))
        self.pend_seq = np.zeros((D, n), np.int64)
        self.pend_any = np.zeros(D, bool)
        self.radio_sent = np.zeros(n, np.int64)
        self.radio_received = np.zeros(n, np.int64)
        self.radio_dropped = np.zeros(n, np.int64)
        self.k = 0
        # the kernels' arguments, named: the bundles hold the arrays above (never rebound)
        self._team = K.Team(prm=self.prm, order=self.order, offsets=self.offsets, informed=self.informed,
                            leader_offset=self.leader_offset, include_self=self.include_self,
                            share_own=self.share_own)
        self._tables = K.Tables(have=self.have, rpos=self.rpos, rvel=self.rvel, rest=self.rest,
                                rspread=self.rspread, rseq=self.rseq,
                                rtime=self.rtime, rstate_t=self.rstate_t, lost=self.lost, received=self.radio_received,
                                counts=self.table_counts, linked=self.linked, m_linked=self.m_linked,
                                view_changed=self.view_changed, view_adj=self.view_adj, budget=self.view_budget,
                                moved=self.view_moved)
        self._robots = K.Robots(body=self.body, tau=self.tau, state=self.state, hand=self.hand,
                                hvel=self.hand_velocity, p_s=self.estimate, fused=self.fused,
                                leader_init=self.leader_init, lx=self.lx, lv=self.lv, u_linked=self.u_linked,
                                xhat=self.xhat, vhat=self.vhat, lhx=self.lhx, lhv=self.lhv, yz=self.yz, u=self.u,
                                dirty=self.dirty, started=self.started, last_event=self.last_event,
                                events=self.events, g=self.g, seq=self.seq, fire=self.fired,
                                sendable=self.sendable, m_norm=self.m_norm, eta=self.eta, eta_t=self.eta_t,
                                spread=self.spread, fused_spread=self.fused_spread, left_out=self.left_out)
        self._out = K.Packets(mask=self.tx_mask, pos=self.m_pos, vel=self.m_vel, est=self.m_est,
                              spread=self.m_spread, seq=self.m_seq)
        self._inbox = [K.Packets(mask=self.pend_mask[d], pos=self.pend_pos[d], vel=self.pend_vel[d],
                                 est=self.pend_est[d], spread=self.pend_spread[d], seq=self.pend_seq[d])
                       for d in range(D)]

    # -- particle filter ------------------------------------------------------------------------
    def _reset_pf(self, i: int) -> None:
        """(i) of the filter: uniform particles, equal weights (ParticleFilter.reset)."""
        N = self.N
        u = self.pf_rngs[i].uniform(self.lo, self.hi, size=(N, 2))
        self.P[i].T[:] = u
        self.log_w[i].fill(0.0)
        self.estimate[i] = self.P[i].mean(axis=1)
        self.spread[i] = cloud_spread(self.P[i], self.estimate[i])

    def _reseed(self, i: int, center, sd: float) -> None:
        """ParticleFilter.reseed for robot i: the same draws from its generator."""
        N = self.N
        idx = reseed_indexes(N, self.sc.particle_filter.reseed_fraction)
        m = len(range(*idx.indices(N)))
        z = self.pf_rngs[i].standard_normal(size=(m, 2))
        self.P[i][:, idx] = np.clip(np.asarray(center, float) + z * sd, self.lo, self.hi).T
        self.log_w[i].fill(0.0)
        self.estimate[i] = self.P[i].mean(axis=1)
        self.spread[i] = cloud_spread(self.P[i], self.estimate[i])
        self.pf_reseeds[i] += 1

    def _resample_and_roughen(self, i: int, total: float) -> None:
        """ParticleFilter._resample_and_roughen for robot i: the same kernels, the same draws."""
        pfc = self.sc.particle_filter
        rng = self.pf_rngs[i]
        w = self.weights[i]
        w *= 1.0 / total  # (13)
        p = self.P[i]
        if pfc.resampler == "systematic":
            ext = resample_systematic(w, rng, p, self._cloud)
        else:
            ext = gather(p, self._resample(w, rng), self._cloud)  # the resampled cloud, its extent
        p[:] = self._cloud
        self.log_w[i].fill(0.0)
        self.pf_resamples[i] += 1
        if pfc.roughening > 0 or pfc.min_jitter > 0:
            sigma = np.maximum(self._rough * np.asarray(ext), pfc.min_jitter)
            if self.counted:  # ParticleFilter's Box-Muller pairs, one a particle
                counter_normals_into(int(self._stream_keys[i]), int(self._drawn[i]), self._z)
                self._drawn[i] += np.uint64(2 * self.N)
                z = self._z
            else:
                z = rng.standard_normal(out=self._z)
            jitter(p, z, sigma, self.lo, self.hi)
        self.estimate[i] = p.mean(axis=1)  # (14)
        self.spread[i] = cloud_spread(p, self.estimate[i])

    def _draw_predict_noise(self) -> None:
        """The batch stream: the rand term of (11), unscaled, for every robot in one call."""
        if self.sc.particle_filter.predict_noise == "uniform":
            self.batch_rng.random(out=self.noise)
        else:
            self.batch_rng.standard_normal(out=self.noise)

    def _sensor_noise_column(self) -> np.ndarray:
        """sqrt(R) rand of each robot's sensor for this tick, drawn a block of ticks ahead."""
        mdl = self.model
        if self._sensor_pos >= _SENSOR_BLOCK:
            if mdl.noise_kind == "none" or mdl.noise_variance == 0:
                self._sensor_noise.fill(0.0)
            else:
                for i, rng in enumerate(self.sensor_rngs):
                    if mdl.noise_kind == "uniform":
                        rng.random(out=self._sensor_noise[i])
                    else:
                        rng.standard_normal(out=self._sensor_noise[i])
                self._sensor_noise *= math.sqrt(mdl.noise_variance)
            self._sensor_pos = 0
        col = self._sensor_noise[:, self._sensor_pos]
        self._sensor_pos += 1
        return col

    def _update_pf(self) -> None:
        """Readings, then (11)-(14) for all robots in one compiled kernel over the rows."""
        mdl = self.model
        d2 = self._d2
        K.sensor_d2(self.hand, self.source[0], self.source[1], mdl._min_d2, d2)
        np.log(d2, out=d2)
        active = self._active
        K.pf_readings(self.hand, d2, self._sensor_noise_column(), mdl.offset, mdl._half_slope,
                      self._readings, active)
        kind = self.sc.particle_filter.predict_noise
        draw = self._draw_in_kernel
        if not active.all():
            self.pf_skipped += ~active
        if kind != "none" and not draw and not self._counted_in_kernel:
            if self.counted:  # gaussian on the counter streams, row by row, as ParticleFilter
                for i in np.flatnonzero(active):
                    counter_normals_into(int(self._stream_keys[i]), int(self._drawn[i]), self.noise[i])
                    self._drawn[i] += np.uint64(2 * ((self.N + 1) // 2))
            elif self.batch_rng is not None:
                self._draw_predict_noise()
            else:  # gaussian: numpy's draws, row by row, for the filters that update
                for i in np.flatnonzero(active):
                    self.pf_rngs[i].standard_normal(out=self.noise[i])
        code = self._code
        self._rows.run()
        upd = code == 0  # the spread of the clouds weighed in expectation, as ParticleFilter.update
        if upd.any():
            sm = self._sums[upd]
            mx = sm[:, 2] / sm[:, 0]
            my = sm[:, 3] / sm[:, 0]
            self.spread[upd] = np.sqrt(np.maximum(0.0, sm[:, 4] / sm[:, 0] - mx * mx - my * my))
        if code.max() > 0:
            for i in np.flatnonzero(code == 2):  # degenerate weights: start again
                self.pf_reinitialisations[i] += 1
                self._reset_pf(i)
            for i in np.flatnonzero(code == 1):
                self._resample_and_roughen(i, float(self._sums[i, 0]))

    # -- ||M|| ------------------------------------------------------------------------------------
    def _update_m_norm(self) -> None:
        """||M|| of (17) for the robots whose view of the graph changed (cached by pattern)."""
        if self.m_fixed is not None:
            self.view_changed.fill(False)
            return
        rows = np.flatnonzero(self.view_changed)
        if not len(rows):
            return
        keys = self._keys[:len(rows)]
        K.view_keys(rows, self.linked, self.view_adj, self.informed, self.order, keys)
        for c, i in enumerate(rows):
            key = keys[c].tobytes()
            val = self._view_cache.get(key)
            if val is None:
                val = self._view_norm(i)
                self._view_cache.put(key, val)
            self.m_norm[i] = val
        self.m_linked[rows] = self.linked[rows]
        self.view_changed[rows] = False

    def _view_norm(self, i: int) -> float:
        """||M|| of robot i's view, M built as RobotCore._m_norm builds it (itself, then by id)."""
        k = K.view_matrix(i, self.linked, self.view_adj, self.informed, self.order, self._view_m)
        m = self._view_m[:k, :k]
        sig = m.tobytes()  # M fixes (a, b): its off-diagonal is -a, its diagonal degree + b
        val = self._m_cache.get(sig)
        if val is None:
            val = spectral_norm(m.copy())
            self._m_cache.put(sig, val)
            self.m_computed += 1
        return val

    # -- the tick ---------------------------------------------------------------------------------
    @property
    def threads_used(self) -> int:
        """Threads the filters' rows run on now (1 where the helpers would be slower)."""
        return self.thread_choice.threads

    @property
    def thread_note(self) -> str:
        """The threads used and why, in one line."""
        return self.thread_choice.describe()

    def step(self) -> None:
        """One tick of every robot, then every body (see the module docstring)."""
        t0 = time.perf_counter_ns()
        self._step()
        self.thread_choice.tick(time.perf_counter_ns() - t0)

    def _step(self) -> None:
        k = self.k
        t = k * self.dt
        slot = k % self.delay
        timeout = self.sc.radio.neighbour_timeout
        if self.pend_any[slot] or timeout > 0:
            K.receive(t, self._inbox[slot], self._tables, self._robots, self.m_fixed is None, timeout,
                      self.prm[K.P_RANGE])
            self.pend_mask[slot].fill(False)
            self.pend_any[slot] = False
        K.sense(self.body, self.prm, self.state, self.hand, self.hand_velocity)
        self._update_pf()
        K.relate(self._team, self._tables, self._robots, self.m_fixed is None)
        after = self.sc.particle_filter.reseed_after
        if after and self.sc.fusion.weights == "spread":  # the detector (RobotCore.step)
            due = self.left_out >= after
            if due.any():
                for i in np.flatnonzero(due):
                    self._reseed(i, self.fused[i].copy(), max(float(self.fused_spread[i]), self.sc.fusion.min_spread))
                    self.left_out[i] = 0
        self._update_m_norm()
        # fused and the leader as the robots used them this tick (act advances the bodies)
        K.act(t, self._team, self._tables, self._robots, self._out)
        self.samples += 1
        if self.fired.any():  # the events' times, for their distribution (one call a tick without any)
            for i in np.flatnonzero(self.fired):
                self.event_ticks[i].append(k)
        sent = self.fired & self.sendable
        if sent.any():
            self.radio_sent += sent
            mask = self.tx_mask
            if self.sc.radio.loss:
                # one draw per (sender, receiver in range), senders then receivers in
                # scenario order: the order in which World's channel draws them
                s_idx, r_idx = np.nonzero(mask)
                lost = self.channel_rng.random(len(s_idx)) < self.sc.radio.loss
                mask[s_idx[lost], r_idx[lost]] = False
                np.add.at(self.radio_dropped, s_idx[lost], 1)
            slot = (k + self.delay) % self.delay
            self.pend_mask[slot] = mask
            self.pend_pos[slot] = self.m_pos
            self.pend_vel[slot] = self.m_vel
            self.pend_est[slot] = self.m_est
            self.pend_spread[slot] = self.m_spread
            self.pend_seq[slot] = self.m_seq
            self.pend_any[slot] = bool(mask.any())
        self.k += 1

    def close(self) -> None:
        """Stop the helper threads now (they also stop when the world is garbage-collected)."""
        self._rows.close()

    def leader_positions(self) -> np.ndarray:
        """(n, 2) the leaders after this tick's step, NaN for robots that host none."""
        out = self.lx.copy()
        out[~(self.informed & self.leader_init)] = np.nan
        return out

    def body_hands(self) -> np.ndarray:
        """(n, 2) hand points of the bodies as they are now, eq. (3)."""
        L = self.sc.robot_model.hand_offset
        b = self.body
        return np.stack([b[:, 0] + L * np.cos(b[:, 2]), b[:, 1] + L * np.sin(b[:, 2])], axis=1)

    # -- a run ------------------------------------------------------------------------------------
    def _sample(self, stepped: bool):
        """(body, hand, fused, leader) now, for :func:`~sim_backend.results.record_run`."""
        if not stepped:
            return self.body[:, :3], self.body_hands(), None, None
        return self.body[:, :3], self.body_hands(), self.fused, self.leader_positions()

    def run(self, progress=None) -> RunResult:
        """Run the scenario's duration, recording as World.run does."""
        n = self.n
        rec = record_run(self.sc, n, self.step, self._sample, progress)
        src = self.source
        stepped = self.sc.steps > 0
        final = self.fused if stepped else np.full((n, 2), np.nan)
        events = [int(e) for e in self.events]
        samples = [self.samples] * n
        return RunResult(
            seed=self.seed, ids=list(self.ids),
            fre=[communication_frequency(e, s) for e, s in zip(events, samples)],
            le=[float(np.hypot(f[0] - src[0], f[1] - src[1])) for f in final],
            events=events, samples=samples,
            **rec,
            counters={
                "pf_resamples": self.pf_resamples.tolist(),
                "pf_reinitialisations": self.pf_reinitialisations.tolist(),
                "pf_reseeds": self.pf_reseeds.tolist(),
                "radio_sent": self.radio_sent.tolist(),
                "radio_received": self.radio_received.tolist(),
                "bad_packets": [0] * n,
                "packets_lost": (self.lost * self.have).sum(axis=1).tolist(),
                "radio_dropped": self.radio_dropped.tolist(),
                "m_norm_computed": self.m_computed,
            },
            event_t=[np.asarray(k, float) * self.dt for k in self.event_ticks])


def run_batch(scenario: Scenario, seed: int, progress=None, noise_streams: str = "per_robot",
              threads: int | None = None) -> RunResult:
    """One seeded run of a scenario in the batch world (its helper threads stopped after)."""
    world = BatchWorld(scenario, seed, noise_streams, threads)
    try:
        return world.run(progress)
    finally:
        world.close()
