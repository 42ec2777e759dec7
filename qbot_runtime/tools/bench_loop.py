"""Benchmark: one robot's real loop at 1 kHz with N = 10 000 particles, on the emulators.

    python -m qbot_runtime.tools.bench_loop [--seconds 20] [--particles 10000] [--rate 1000] [--json PATH]
                                      [--radio xbee|udp] [--flood none|forged|random]
                                      [--flood-from peer|other] [--legit-rate HZ] [--set KEY=VALUE ...]

Starts the emulation of ``config/paper_experiment.yaml`` (or ``--config``), runs robot 1's
``qbot run`` runtime in this process with its real drivers (XBee on a pty, NatNet on
loopback, Kobuki and signal module on ptys) and its trial log, and reports the achieved
rate, overruns and skipped ticks, the per-stage p50/p99 times, and the failsafe's
transitions. With the XBee (the default) the emulators are threads of this process; this is
a benchmark, not a test.

Radio flood
-----------
``--radio udp`` gives robot 1 a unicast UDP radio on 127.0.0.1 (its one peer: robot 2's
address) instead of its XBee, and ``--flood forged`` or ``--flood random`` (which imply
``--radio udp``) start a flooder *process* that sends to that port as fast as one core can:

``forged``  QBOT_STATE frames of team ids 2 and 3, well formed with a valid CRC, their
            timestamps and sequence numbers moving on, signed with a wrong key;
``random``  datagrams of 8..84 random bytes (from a seeded generator).

By default the flood comes from robot 2's own address (``--flood-from peer``: a spoofed
source, which the radio's peer filter cannot tell from robot 2); ``--flood-from other``
sends it from another port. The same process sends robot 2's genuine frames (the team key,
the wall clock) at ``--legit-rate`` (100 Hz) in between, so the report shows how many of a
real neighbour's frames still got through. With the UDP radio the emulators run in a process
of their own; with two CPUs or more this process (the robot's computer: the loop and its
drivers' threads) is pinned to all but the last CPU, and the emulators and the flooder to the
last one. The report adds what the flooder sent, what the robot's radio, the kernel
(``SO_RXQ_OVFL``) and the node (``rx_over_budget``) dropped, and the codec's counters.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing
import os
import socket
import sys
import tempfile
import time
from pathlib import Path

from qbot_runtime.registry import resolve
from qbot_runtime.config.robot_file import load_robot_config
from qbot_runtime.runtime.robot_runtime import RobotRuntime

DEFAULT_CONFIG = Path(__file__).resolve().parents[2] / "config" / "paper_experiment.yaml"
FLOODS = ("none", "forged", "random")
_POOL = 1024  # distinct flood datagrams, sent round and round


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _flood_pool(kind: str, seed: int) -> list[bytes]:
    """The datagrams of a flood: forged frames (wrong key) or random bytes."""
    import hashlib

    import numpy as np

    from qbot_runtime.comm.mavlink_codec import MavlinkCodec
    from qbot_runtime.comm.packets import StateMessage

    rng = np.random.default_rng(seed)
    if kind == "random":
        return [rng.bytes(int(n)) for n in rng.integers(8, 85, _POOL)]
    wrong_key = hashlib.sha256(rng.bytes(32)).digest()
    forgers = {i: MavlinkCodec(i, key=wrong_key) for i in (2, 3)}
    pool = []
    for k in range(_POOL):
        sender = 2 + k % 2
        msg = StateMessage(sender, k * 1e-3, (float(rng.uniform(0, 4)), float(rng.uniform(0, 4))), (0.1, 0.1),
                           (3.0, 3.0), k & 0xFF, k & 0xFF)
        pool.append(forgers[sender].encode(msg))
    return pool


def _flooder(kind: str, port: int, peer_port: int, from_peer: bool, key: bytes, cpu: int | None,
             seconds: float, legit_rate: float, legit_state: tuple, seed: int, ready, results) -> None:
    """The flooder process: floods 127.0.0.1:``port`` and sends robot 2's real frames."""
    if cpu is not None and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {cpu})
    from qbot_runtime.comm.mavlink_codec import MavlinkCodec
    from qbot_runtime.comm.packets import StateMessage

    # robot 2's radio is 127.0.0.1:peer_port, robot 1's one peer: it sends robot 2's frames
    # and is never read (robot 1's frames to it are dropped by the kernel, no ICMP comes back).
    # The flood comes from the same address (SO_REUSEPORT: a spoofed source, the worst case,
    # which the radio's peer filter cannot tell apart) or, with from_peer false, another port.
    def bound(port):
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        sock.bind(("127.0.0.1", port))
        return sock

    legit = bound(peer_port)
    flood = bound(peer_port if from_peer else 0)
    pool = _flood_pool(kind, seed) if kind != "none" else []
    codec = MavlinkCodec(2, key=key)
    position, velocity, estimate = legit_state
    dest = ("127.0.0.1", port)
    sent = legit_sent = errors = 0
    period = 1.0 / legit_rate if legit_rate > 0 else None
    ready.set()
    t0 = time.monotonic()
    end = t0 + seconds
    next_legit = t0
    i = 0
    while True:
        now = time.monotonic()
        if now >= end:
            break
        if period is not None and now >= next_legit:
            msg = StateMessage(2, now - t0, position, velocity, estimate, legit_sent & 0xFF, legit_sent & 0xFF)
            legit.sendto(codec.encode(msg), dest)
            legit_sent += 1
            next_legit += period
        if not pool:
            time.sleep(min(period or 0.01, max(0.0, next_legit - time.monotonic())))
            continue
        for _ in range(256):
            try:
                flood.sendto(pool[i], dest)
                sent += 1
            except OSError:
                errors += 1
            i = (i + 1) % len(pool)
    results.put({"flood_sent": sent, "flood_send_errors": errors, "legit_sent": legit_sent,
                 "flood_rate_per_s": sent / seconds})
    for sock in (flood, legit):
        sock.close()


def _emulator(config, out_dir: str, overrides: list, cpu: int | None, ready, stop, files) -> None:
    """The emulation in a process of its own (the robot's world, not the robot's computer)."""
    if cpu is not None and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {cpu})
    Emulation = resolve("sim.emulation")
    with Emulation(config, Path(out_dir), overrides=overrides) as emu:
        files.put({rid: str(path) for rid, path in emu.robot_files.items()})
        ready.set()
        stop.wait()


def _udp_robot_file(robot_file: Path, robot_id: int, port: int, peer_port: int) -> Path:
    """Robot ``robot_id``'s file with a unicast UDP radio on ``port``."""
    from qbot_runtime.config.robot_file import dump_robot_file

    rc = load_robot_config(robot_file)
    rf = rc.file
    devices = dataclasses.replace(rf.devices, radio=f"udp://127.0.0.1:{port}?peers=127.0.0.1:{peer_port}")
    path = rc.path.with_name(f"robot{robot_id}-udp.yaml")
    path.write_text(dump_robot_file(dataclasses.replace(rf, devices=devices)))
    return path


def _counters(obj) -> dict | None:
    if obj is None:
        return None
    if dataclasses.is_dataclass(obj):
        return {k: (dict(v) if isinstance(v, dict) else v) for k, v in dataclasses.asdict(obj).items()}
    return dict(obj)


def _run_robot(robot_file: Path, log_path: Path, seconds: float, on_open=None, cpus=None) -> dict:
    """Open robot 1's runtime on ``robot_file``, run it, return its figures and counters."""
    rc = load_robot_config(robot_file)
    rt = RobotRuntime(rc, log_path=log_path, status=False)
    with rt:
        dev = rt.devices["radio"]
        if on_open is not None:
            on_open(rc)
        t_start = rt.clock.now()
        rt.run(duration=seconds, cpus=cpus)
        radio_counters = _counters(dev.counters)
        radio_extra = {k: getattr(dev, k) for k in ("echoes", "kernel_drops") if hasattr(dev, k)}
    st, node = rt.stats, rt.node
    doc = {"ticks": st.ticks, "achieved_rate_hz": st.achieved_rate, "overruns": st.overruns,
           "skipped": st.skipped, "overrun_fraction": st.overruns / max(1, st.ticks),
           "tick_us_p50": st.tick_p50 * 1e6, "tick_us_p99": st.tick_p99 * 1e6,
           "tick_us_max": st.tick_max * 1e6, "max_lateness_ms": st.max_lateness * 1e3,
           "stages_us": rt.timer.snapshot(), "radio_counters": radio_counters, **radio_extra,
           "codec": rt.codec.counters.as_dict(), "node_bad_packets": node.bad_packets,
           "final_mode": getattr(getattr(rt, "mode", None), "name", None),
           "failsafe_transitions": rt.supervisor.failsafe.transition_count,
           "failsafe_causes": [f"{tr.from_mode.name}->{tr.to_mode.name} {getattr(tr.cause, 'name', tr.cause)} "
                               f"at {tr.t - t_start:.2f} s" for tr in rt.supervisor.failsafe.transitions]}
    for name in ("rx_over_budget", "conflict_count"):
        if hasattr(node, name):
            doc[f"node_{name}"] = getattr(node, name)
    return doc


def bench_loop(config=DEFAULT_CONFIG, seconds: float = 20.0, particles: int = 10000, rate: float = 1000.0,
               radio: str = "xbee", flood: str = "none", legit_rate: float = 100.0, seed: int = 0,
               flood_from: str = "peer", overrides=()) -> dict:
    """Run the benchmark (see the module docstring); returns its figures."""
    if flood not in FLOODS:
        raise ValueError(f"flood must be one of {FLOODS}, got {flood!r}")
    if radio not in ("xbee", "udp"):
        raise ValueError(f"radio must be xbee or udp, got {radio!r}")
    if flood_from not in ("peer", "other"):
        raise ValueError(f"flood_from must be peer or other, got {flood_from!r}")
    if flood != "none":
        radio = "udp"
    overrides = [f"particle_filter.particles={particles}", f"sim.dt={1.0 / rate!r}", *overrides]
    head = {"seconds": seconds, "particles": particles, "rate_hz": rate, "radio": radio, "flood": flood,
            "flood_from": flood_from if flood != "none" else None, "overrides": overrides}
    with tempfile.TemporaryDirectory() as tmp:
        if radio == "xbee":  # the emulators as threads of this process, as in the first version
            Emulation = resolve("sim.emulation")
            with Emulation(config, Path(tmp) / "dev", overrides=overrides) as emu:
                return {**head, **_run_robot(emu.robot_files[1], Path(tmp) / "robot1.mcap", seconds)}
        return {**head, **_udp_bench(config, Path(tmp), overrides, seconds, flood, legit_rate, seed,
                                     flood_from == "peer")}


def _udp_bench(config, tmp: Path, overrides: list, seconds: float, flood: str, legit_rate: float,
               seed: int, from_peer: bool) -> dict:
    """Robot 1 on a UDP radio in this process; the emulators and the flooder in two others.

    With two CPUs or more, this process (the robot's computer: the loop and its drivers'
    threads) is pinned to all but the last one and the two other processes (the robot's
    world and the attacker) to the last one. The whole process, not only the loop thread:
    a driver thread that holds the GIL while the flooder's CPU preempts it would stall the
    loop, which measures the machine's scheduler rather than the robot.
    """
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    other = cpus[-1] if len(cpus) > 1 else None
    loop_cpus = cpus[:-1] if other is not None else cpus
    ctx = multiprocessing.get_context("spawn")
    emu_ready, emu_stop, files = ctx.Event(), ctx.Event(), ctx.Queue()
    emulator = ctx.Process(target=_emulator, name="qbot-emulation", daemon=True,
                           args=(config, str(tmp / "dev"), overrides, other, emu_ready, emu_stop, files))
    flooder = results = None
    extra: dict = {}
    if other is not None:  # the robot's whole process, its drivers' threads too (see above)
        os.sched_setaffinity(0, set(loop_cpus))
    try:
        emulator.start()
        if not emu_ready.wait(120.0):
            raise RuntimeError("the emulation process did not start")
        robot_files = {int(k): Path(v) for k, v in files.get(timeout=10.0).items()}
        port, peer_port = _free_udp_port(), _free_udp_port()
        robot_file = _udp_robot_file(robot_files[1], 1, port, peer_port)

        def start_flooder(rc):
            nonlocal flooder, results
            from qbot_runtime.comm.mavlink_codec import load_key

            r2 = next(r for r in rc.scenario.robots if r.id == 2)
            ready, results = ctx.Event(), ctx.Queue()
            key = load_key(rc.resolve(rc.file.security.key_file))
            flooder = ctx.Process(target=_flooder, name="qbot-flooder", daemon=True, args=(
                flood, port, peer_port, from_peer, key, other, seconds + 1.0, legit_rate,
                (tuple(r2.position), (0.0, 0.0), (2.0, 2.0)), seed, ready, results))
            flooder.start()
            if not ready.wait(60.0):
                raise RuntimeError("the flooder process did not start")

        doc = _run_robot(robot_file, tmp / "robot1.mcap", seconds, start_flooder)
        if flooder is not None:
            flooder.join(timeout=seconds + 30.0)
            extra = results.get(timeout=10.0)
    finally:
        emu_stop.set()
        for proc in (flooder, emulator):
            if proc is not None:
                proc.join(timeout=10.0)
                if proc.is_alive():
                    proc.terminate()
        if other is not None:
            os.sched_setaffinity(0, set(cpus))
    return {"loop_cpus": loop_cpus, "flood_cpu": other, **doc, **extra}


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m qbot_runtime.tools.bench_loop", description=__doc__.splitlines()[0])
    p.add_argument("--config", type=Path, default=DEFAULT_CONFIG, metavar="YAML",
                   help=f"the scenario whose robot 1 runs (default: config/{DEFAULT_CONFIG.name})")
    p.add_argument("--seconds", type=float, default=20.0, metavar="S", help="how long the loop runs (default: 20)")
    p.add_argument("--particles", type=int, default=10000, metavar="N", help="particles (default: 10000)")
    p.add_argument("--rate", type=float, default=1000.0, metavar="HZ", help="loop rate, 1 / sim.dt (default: 1000)")
    p.add_argument("--radio", choices=("xbee", "udp"), default="xbee",
                   help="the robot's radio: the emulated XBee on a pty or a UDP socket on loopback (default: xbee)")
    p.add_argument("--flood", choices=FLOODS, default="none",
                   help="flood the robot's UDP radio (implies --radio udp; default: none)")
    p.add_argument("--legit-rate", type=float, default=100.0,
                   help="robot 2's genuine frames per second (UDP radio; default: 100)")
    p.add_argument("--flood-from", choices=("peer", "other"), default="peer",
                   help="the flood's source: robot 2's own address (spoofed, default) or another port")
    p.add_argument("--seed", type=int, default=0, help="seed of the flood's random bytes and positions (default: 0)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="a scenario override, as qbot sim --set (repeatable; default: none)")
    p.add_argument("--json", type=Path, default=None, metavar="PATH", help="write the results as JSON (default: none)")
    return p


def main(argv=None) -> int:
    a = _parser().parse_args(argv)
    doc = bench_loop(a.config, a.seconds, a.particles, a.rate, a.radio, a.flood, a.legit_rate, a.seed, a.flood_from,
                     a.overrides)
    print(f"{doc['ticks']} ticks in {a.seconds:g} s: achieved {doc['achieved_rate_hz']:.1f} Hz of {a.rate:g}, "
          f"{doc['overruns']} overruns ({100 * doc['overrun_fraction']:.2f} %), {doc['skipped']} skipped; "
          f"mode {doc['final_mode']} at the end, {doc['failsafe_transitions']} failsafe transitions"
          + (f" ({'; '.join(doc['failsafe_causes'])})" if doc["failsafe_causes"] else ""))
    for stage, s in doc["stages_us"].items():
        print(f"  {stage:<11} p50 {s['p50_us']:8.1f} us   p99 {s['p99_us']:8.1f} us")
    print(f"  {'whole tick':<11} p50 {doc['tick_us_p50']:8.1f} us   p99 {doc['tick_us_p99']:8.1f} us"
          f"   max {doc['tick_us_max']:8.1f} us")
    if doc["radio"] == "udp":
        c, rc = doc["codec"], doc["radio_counters"]
        print(f"  radio {doc['radio']}, flood {doc['flood']} from CPU {doc['flood_cpu']}, loop on CPUs {doc['loop_cpus']}")
        if "flood_sent" in doc:
            print(f"  flooder sent {doc['flood_sent']} ({doc['flood_rate_per_s']:.0f}/s), robot 2 sent {doc['legit_sent']}")
        print(f"  radio received {rc['received']}, errors {rc['errors']}"
              + (f", kernel drops {doc['kernel_drops']}" if "kernel_drops" in doc else ""))
        print(f"  codec accepted {c['accepted']}, dropped {c['dropped']} "
              f"({', '.join(f'{k} {v}' for k, v in c.items() if k not in ('accepted', 'dropped', 'encoded') and v)})"
              + (f"; node over budget {doc['node_rx_over_budget']}" if "node_rx_over_budget" in doc else ""))
    if a.json:
        a.json.write_text(json.dumps(doc, indent=2, default=str) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
