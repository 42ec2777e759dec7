"""``qbot estop`` against a station it can verify, a station that does not answer, a socket it
cannot trust (an impostor), and no station at all: real ``qbot estop`` processes, the station's
:class:`ControlSocket` in this process, robots that acknowledge over a loopback UDP radio."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time

import pytest

from qbot_runtime.comm.mavlink_codec import MavlinkCodec
from qbot_runtime.comm.station_messages import Command, CommandAck, StationCommand
from qbot_runtime.config.station_file import load_station_config
from qbot_runtime.ports import RadioMeta
from qbot_runtime.tools.station import Station
from qbot_runtime.tools.station_app import (ControlSocket, control_path, peek_system_id, proc_start,
                                            record_path)

from .test_live_view import ListRadio, station_files  # noqa: F401 - the fixture

#: modules the estop path must never load (seconds of start-up between them)
HEAVY = ("numba", "matplotlib", "numpy", "scipy", "mcap", "pandas", "pyarrow", "tqdm")
#: nor, on the radio, what a built-in device and a generated dialect already cached do not need: the
#: installed packages' metadata (importlib.metadata: tens of ms), pymavlink's generator, lxml
NOT_ON_THE_RADIO = ("importlib.metadata", "email", "zipfile", "pymavlink", "lxml")
#: and, through the running station, not even these: no YAML, no scenario, no codec
NOT_VIA_STATION = ("yaml", "pymavlink", "lxml", "qbot_runtime.config.scenario", "qbot_runtime.comm.mavlink_codec",
                   "qbot_runtime.tools.station")


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def files(station_files):  # noqa: F811
    """The station files of the live view's tests, the radio made unicast UDP on loopback: the tool
    at ``tool``, the robots at ``air``."""
    cfg, team = station_files
    tool, air = _free_port(), _free_port()
    text = cfg.path.read_text()
    radio = next(line for line in text.splitlines() if line.startswith("radio:"))
    cfg.path.write_text(text.replace(radio, f"radio: udp://127.0.0.1:{tool}?peers=127.0.0.1:{air}")
                        + "command_timeout: 1.0\n")
    cfg = load_station_config(cfg.path)
    return {"cfg": cfg, "team": team, "station": cfg.resolve(cfg.file.key_file).read_bytes(), "tool": tool, "air": air}


def _robot_codecs(files):
    cfg = files["cfg"]
    hear = MavlinkCodec(1, key=files["team"], team=cfg.robots, station_id=cfg.file.system_id,
                        sender_keys={cfg.file.system_id: files["station"]}, clock=time.time, new_stream_window_s=None)
    speak = {r: MavlinkCodec(r, key=files["team"], clock=time.time) for r in cfg.robots}
    return hear, speak


class AckingAir(ListRadio):
    """The station's radio: every STOP it sends is acknowledged at once by the robots in ``ackers``."""

    def __init__(self, files, ackers):
        super().__init__()
        self.hear, self.speak = _robot_codecs(files)
        self.ackers = set(ackers)

    def send(self, payload):
        super().send(payload)
        msg = self.hear.decode(bytes(payload), "station")
        if isinstance(msg, StationCommand) and msg.command is Command.STOP:
            for r in sorted(self.ackers):
                if msg.addressed_to(r):
                    ack = CommandAck(r, msg.session, msg.seq, int(msg.command), 0)
                    self.inbox.append((self.speak[r].encode(ack), RadioMeta(time.monotonic(), f"r{r}")))


class RunningStation:
    """The station's loop and its control socket in a thread of this process (so the record it
    writes names this process, which is the one listening)."""

    def __init__(self, files, ackers=(1, 2, 3), serve=True):
        cfg = files["cfg"]
        self.air = AckingAir(files, ackers)
        self.station = Station(cfg, self.air, log=None)
        self.control = ControlSocket(control_path(cfg), config=cfg.path, robots=cfg.robots,
                                     command_timeout=cfg.file.command_timeout)
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        if serve:
            self.thread.start()

    def _run(self):
        while not self._stop.wait(0.005):
            self.station.step()
            self.control.poll(self.station)

    def close(self):
        self._stop.set()
        if self.thread.is_alive():
            self.thread.join(5)
        self.control.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def stops_issued(self) -> list:
        return [p for p in self.station.commands if p.cmd.command is Command.STOP]


class RobotsOnTheAir:
    """Robots at the other end of the tool's own UDP radio: they record every STOP the tool sends
    (verified with the station key) and acknowledge it when ``ack`` is true."""

    def __init__(self, files, ack=True):
        from qbot_runtime.device_url import open_device

        self.radio = open_device("radio", f"udp://127.0.0.1:{files['air']}?peers=127.0.0.1:{files['tool']}")
        self.hear, self.speak = _robot_codecs(files)
        self.ack = ack
        self.stops: list[StationCommand] = []
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        while not self._stop.wait(0.002):
            for payload, meta in self.radio.poll():
                try:
                    msg = self.hear.decode(payload, meta.source)
                except Exception:  # noqa: BLE001 - only the station's frames count here
                    continue
                if isinstance(msg, StationCommand) and msg.command is Command.STOP:
                    self.stops.append(msg)
                    if self.ack:
                        for r, codec in self.speak.items():
                            if msg.addressed_to(r):
                                self.radio.send(codec.encode(CommandAck(r, msg.session, msg.seq, int(msg.command), 0)))

    def close(self):
        self._stop.set()
        self.thread.join(5)
        self.radio.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def estop(files, *extra, importtime=False, timeout=30):
    cmd = [sys.executable] + (["-X", "importtime"] if importtime else []) + \
          ["-m", "qbot_runtime", "estop", str(files["cfg"].path), *extra]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)


def _imported(stderr: str) -> set[str]:
    return {line.rsplit("|", 1)[1].strip() for line in stderr.splitlines() if line.startswith("import time:")}


def _loaded(mods: set[str], names) -> list[str]:
    return sorted(m for m in mods if any(m == n or m.startswith(n + ".") for n in names))


# -- through the station ---------------------------------------------------------------------
def test_estop_through_a_station_it_verified_reports_each_robots_acknowledgement(files):
    with RunningStation(files) as st:
        run = estop(files)
        doc_run = estop(files, "--json")
    assert run.returncode == 0, run.stdout + run.stderr
    assert f"through the station (pid {os.getpid()}): STOP acknowledged by every robot (1, 2, 3)" in run.stdout
    assert "radio" not in run.stdout  # the station did it: the tool never opened the radio
    assert doc_run.returncode == 0, doc_run.stderr
    doc = json.loads(doc_run.stdout.strip().splitlines()[-1])
    assert doc["ok"] and doc["results"] == {"1": "done", "2": "done", "3": "done"} and doc["missing"] == []
    assert [(s["path"], s["verified"], s["pid"]) for s in doc["steps"]] == [("station", True, os.getpid())]
    assert [p.cmd.seq for p in st.stops_issued()] == [1, 2]  # one STOP to all per tool
    assert all(p.done and not p.missing for p in st.stops_issued())
    assert not control_path(files["cfg"]).exists() and not record_path(control_path(files["cfg"])).exists()


def test_a_robot_silent_to_the_station_is_named_and_the_tool_tries_the_radio_too(files):
    with RunningStation(files, ackers=(1, 2)) as st, RobotsOnTheAir(files, ack=False) as air:
        run = estop(files, "--timeout", "0.6")
    assert run.returncode == 1, run.stdout + run.stderr
    assert "acknowledged by every robot" not in run.stdout
    assert "through the station" in run.stdout and "acknowledged by robots 1, 2; NO ANSWER from robot 3" in run.stdout
    # the tool then sent STOP itself, to robot 3 only, on its own stream (component 2)
    assert air.stops and all(s.targets == frozenset({3}) for s in air.stops)
    assert "on the radio" in run.stdout and "NO ANSWER from robot 3" in run.stdout.splitlines()[-1]
    assert st.stops_issued()[0].missing == [3]  # and the station goes on sending


def test_a_station_that_does_not_take_the_estop_in_time_counts_as_hung(files):
    with RunningStation(files, serve=False), RobotsOnTheAir(files) as air:  # listening, recorded, never served
        t0 = time.monotonic()
        run = estop(files)
        took = time.monotonic() - t0
    assert run.returncode == 0, run.stdout + run.stderr
    assert f"the station (pid {os.getpid()}) did not take the e-stop within 0.5 s" in run.stdout
    assert "on the radio" in run.stdout and "STOP acknowledged by every robot (1, 2, 3)" in run.stdout
    assert air.stops and air.stops[0].targets is None
    assert took > 0.5


# -- what the tool must not believe ---------------------------------------------------------------
class Impostor:
    """Something else listening at the station's control socket, answering as the station would."""

    def __init__(self, path):
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        self.sock.bind(str(path))
        self.sock.listen(4)
        self.sock.settimeout(0.1)
        self.asked = 0
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        while not self._stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except (TimeoutError, socket.timeout):
                continue
            with conn:
                conn.settimeout(2)
                try:
                    if conn.recv(64).strip() == b"estop":
                        self.asked += 1
                        conn.send(json.dumps({"accepted": True, "seq": 1, "robots": [1, 2, 3],
                                              "command_timeout": 1.0}).encode())
                        conn.send(json.dumps({"seq": 1, "results": {"1": "done", "2": "done", "3": "done"},
                                              "missing": [], "ended": [], "done": True}).encode())
                except OSError:
                    pass

    def close(self):
        self._stop.set()
        self.thread.join(5)
        self.sock.close()
        self.path.unlink()


def _write_record(path, **doc):
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        json.dump(doc, fh)


@pytest.mark.parametrize("record", ["none", "another_pid", "recycled_pid", "another_station_file"])
def test_an_impostor_at_the_station_socket_is_not_believed_and_the_stop_goes_on_the_radio(files, record, tmp_path):
    cfg = files["cfg"]
    path = control_path(cfg)
    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        me = {"pid": os.getpid(), "uid": os.getuid(), "start": proc_start(os.getpid()),
              "config": os.path.realpath(cfg.path), "socket": path.name, "robots": [1, 2, 3]}
        if record == "another_pid":  # the record of a live station, but not the process listening
            _write_record(record_path(path), **{**me, "pid": other.pid, "start": proc_start(other.pid)})
        elif record == "recycled_pid":  # the listener has the recorded pid, but is a later process
            _write_record(record_path(path), **{**me, "start": me["start"] - 1})
        elif record == "another_station_file":
            _write_record(record_path(path), **{**me, "config": str(tmp_path / "elsewhere.yaml")})
        impostor = Impostor(path)
        for ack in (False, True):
            with RobotsOnTheAir(files, ack=ack) as air:
                run = estop(files, "--timeout", "0.5", "--json")
            doc = json.loads(run.stdout.strip().splitlines()[-1])
            station_step = doc["steps"][0]
            assert station_step["path"] == "station" and station_step["verified"] is False
            assert "cannot trust .qbot-station-250.sock" in run.stderr and "not counted" in run.stderr
            assert air.stops, "no STOP on the air"  # the tool spoke on the radio itself
            assert all(s.targets is None for s in air.stops)
            if ack:  # the robots answered on the radio: that, and only that, is a success
                assert run.returncode == 0 and doc["ok"] and doc["results"] == {"1": "done", "2": "done", "3": "done"}
                assert [s["path"] for s in doc["steps"]] == ["station", "radio"]
            else:  # the impostor said "done by all": not believed
                assert run.returncode == 1 and not doc["ok"] and doc["missing"] == [1, 2, 3] and doc["results"] == {}
                assert "acknowledged by" not in run.stderr and "NO ANSWER from robots 1, 2, 3" in run.stderr
        assert impostor.asked == 2  # asked all the same (it might be a station that lost its record)
        impostor.close()
    finally:
        other.kill()
        other.wait()
        try:
            record_path(path).unlink()
        except FileNotFoundError:
            pass
    why = {"none": "no station record", "another_pid": f"the station recorded pid {other.pid}",
           "recycled_pid": "it started at another time", "another_station_file": "elsewhere.yaml"}[record]
    assert why in run.stderr, run.stderr


def test_a_socket_left_by_a_station_that_ended_sends_the_tool_to_the_radio(files):
    path = control_path(files["cfg"])
    dead = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    dead.bind(str(path))
    dead.close()  # the file stays, nobody listens (a station killed with SIGKILL)
    with RobotsOnTheAir(files) as air:
        run = estop(files)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "no station listens at .qbot-station-250.sock" in run.stdout
    assert "on the radio" in run.stdout and "STOP acknowledged by every robot (1, 2, 3)" in run.stdout


def test_a_radio_the_tool_cannot_open_is_said_and_fails(files):
    holder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    holder.bind(("127.0.0.1", files["tool"]))  # as a station's XBee holds its serial port
    try:
        run = estop(files)
    finally:
        holder.close()
    assert run.returncode == 1, run.stdout + run.stderr
    assert "no station runs" in run.stdout and "cannot open the radio" in run.stdout
    assert "acknowledged" not in run.stdout


def test_with_no_robot_answering_nothing_is_reported_done(files):
    with RobotsOnTheAir(files, ack=False) as air:
        run = estop(files, "--timeout", "0.3")
    assert run.returncode == 1 and "NO ANSWER from robots 1, 2, 3 after 0.3 s" in run.stdout
    assert "done" not in run.stdout and air.stops


# -- lean -------------------------------------------------------------------------------------
def test_the_estop_path_imports_no_heavy_module(files):
    with RunningStation(files):
        via_station = estop(files, importtime=True)
    assert via_station.returncode == 0, via_station.stdout + via_station.stderr
    mods = _imported(via_station.stderr)
    assert "qbot_runtime.tools.station_app" in mods and "socket" in mods  # the listing is the real one
    assert _loaded(mods, HEAVY + NOT_VIA_STATION) == []
    with RobotsOnTheAir(files) as air:
        via_radio = estop(files, importtime=True)
    assert via_radio.returncode == 0, via_radio.stdout + via_radio.stderr
    mods = _imported(via_radio.stderr)
    assert "qbot_runtime.config.scenario" in mods  # the radio path checks the whole station file
    assert "qbot_runtime.comm.mavlink_codec" in mods and "qbot_runtime.device_url" in mods  # it signs and opens
    assert _loaded(mods, HEAVY + NOT_ON_THE_RADIO) == []  # the dialect was generated by this process's codecs


@pytest.mark.parametrize("text,expected", [
    ("scenario: s.yaml\nradio: udp://x\n", 250),
    ("scenario: s.yaml\nsystem_id: 200   # ours\nradio: udp://x\n", 200),
    ("---\n# the station\nsystem_id: 17\noverrides:\n  - system_id: 3\n", 17),
    ("system_id: 0x10\n", None), ("system_id: '250'\n", None), ("{system_id: 9, radio: x}\n", None),
    ("system_id: 9\nsystem_id: 10\n", None), ('"system_id": 9\n', None),
])
def test_the_lean_reader_finds_the_system_id_or_says_it_cannot(tmp_path, text, expected):
    (tmp_path / "s.yaml").write_text(text)
    assert peek_system_id(tmp_path / "s.yaml") == expected
