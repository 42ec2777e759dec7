"""The command line: tables, JSON, plots, and one clean message for bad input."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from qbot_runtime.tools.cli import main

from .conftest import CONFIG

CASE1 = str(CONFIG / "paper_case1.yaml")
SHORT = ["--set", "sim.duration=0.5", "--set", "particle_filter.particles=500", "--quiet"]


def test_sim_table_json_and_plots(tmp_path, capsys):
    out = tmp_path / "r.json"
    rc = main(["sim", CASE1, "--runs", "2", "--jobs", "2", "--seed", "4", "--json", str(out),
               "--plot", str(tmp_path / "fig"), *SHORT])
    assert rc == 0
    text = capsys.readouterr().out
    # shorter and with fewer particles than the paper: its Table 3 is not printed beside these numbers
    assert "Robot 1" in text and "Table 3" not in text and "1.81 (0.44)" not in text
    assert text.startswith("paper_case1 [sim.duration=0.5, particle_filter.particles=500]:")
    assert "its paper table is not shown" in text
    doc = json.loads(out.read_text())
    assert doc["run_count"] == 2 and doc["seed"] == 4 and len(doc["robots"]) == 3
    assert doc["scenario"].startswith("paper_case1 [") and doc["paper_table"] is None
    assert doc["overrides"] == ["sim.duration=0.5", "particle_filter.particles=500"]
    assert set(doc["robots"][0]) == {"id", "fre_mean", "fre_std", "fre_median", "fre_max", "le_mean", "le_std",
                                     "le_median", "le_p90", "le_max", "inter_event_s"}
    assert doc["wall_s"] > 0
    # every run by itself, and the summary is theirs
    assert [r["seed"] for r in doc["runs"]] == [4, 5]
    for k, robot in enumerate(doc["robots"]):
        per_run = [run["robots"][k] for run in doc["runs"]]
        assert {tuple(sorted(x)) for x in per_run} == {("events", "filter_reseeds", "filter_resets", "fre", "id", "le", "samples")}
        les = [x["le"] for x in per_run]
        assert robot["le_mean"] == pytest.approx(sum(les) / 2) and robot["le_max"] == max(les)
        assert robot["le_median"] <= robot["le_p90"] <= robot["le_max"]
        gaps = robot["inter_event_s"]
        assert gaps["count"] == sum(x["events"] - 1 for x in per_run)  # one interval between two events
        assert 0 < gaps["min"] <= gaps["median"] <= gaps["max"] <= 0.5
    assert "LE median" in text and "LE worst" in text
    for name in ("trajectories.png", "localisation_error.png", "le_distribution.png", "inter_event_times.png"):
        assert (tmp_path / "fig" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_parallel_and_serial_runs_agree(tmp_path):
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    assert main(["sim", CASE1, "--runs", "2", "--jobs", "1", "--json", str(a), *SHORT]) == 0
    assert main(["sim", CASE1, "--runs", "2", "--jobs", "2", "--json", str(b), *SHORT]) == 0
    ra, rb = json.loads(a.read_text())["robots"], json.loads(b.read_text())["robots"]
    assert ra == rb


def test_check_gains_states_theorem_1_honestly(capsys):
    assert main(["check-gains", CASE1]) == 0
    out = capsys.readouterr().out
    assert "k_1 = 0" in out and "FAILS" in out and "u_min" in out
    assert "[    holds] beta > sqrt(alpha / u_min)" in out


def test_check_gains_states_the_event_rule_and_measures_it(capsys):
    # ||M|| = 4 here: 4 (2 17 3 + 22 50) = 4808/s, so epsilon 1 bounds the gap at 0.208 ms
    assert main(["check-gains", CASE1, "--set", "particle_filter.particles=300", "--set", "sim.duration=2",
                 "--measure"]) == 0
    out = capsys.readouterr().out
    assert "event rule (16)-(17): dynamic, hold linear" in out
    assert "grows at most 4808/s" in out and "at least 0.208 ms" in out
    assert "[    holds] dt (lambda + 1/theta) <= 1" in out
    measured = [ln for ln in out.splitlines() if ln.strip().startswith("robot ")]
    assert len(measured) == 3 and all("min " in ln and "fre_i" in ln for ln in measured)
    # theta so small that eta may turn negative between ticks without the clamp: said
    assert main(["check-gains", CASE1, "--set", "trigger.theta=0.0005"]) == 0
    assert "[    FAILS] dt (lambda + 1/theta) <= 1" in capsys.readouterr().out
    assert main(["check-gains", CASE1, "--set", "trigger.rule=literal"]) == 0
    assert "no floor" in capsys.readouterr().out


@pytest.mark.parametrize("args,needle", [
    (["sim", "no/such.yaml"], "no/such.yaml: file not found"),
    (["sim", CASE1, "--set", "particle_filter.partikles=3"], "unknown key 'partikles'"),
    (["sim", CASE1, "--set", "particle_filter.particles=0"], "particle_filter.particles: must be in 1..100000000"),
    (["sim", CASE1, "--set", "particle_filter.particles=-5"], "particle_filter.particles: must be in 1..100000000"),
    (["sim", CASE1, "--set", "source=[31, 2]"], "source: [31.0, 2.0] lies outside the arena"),
])
def test_bad_input_one_message_nonzero_exit(args, needle, capsys):
    assert main(args) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err and err.count("\n") == 1


def test_malformed_config_via_the_installed_command(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nsource: [1, 1\n")
    proc = subprocess.run([sys.executable, "-m", "qbot_runtime.tools.cli", "sim", str(bad)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "not valid YAML" in proc.stderr and "Traceback" not in proc.stderr


def test_config_keys_lists_defaults(capsys):
    assert main(["config-keys"]) == 0
    out = capsys.readouterr().out
    assert "field.log_base = 'e'" in out and "trigger.rule = 'dynamic'" in out and "consensus.own_state = 'current'" in out


def test_every_option_of_every_command_says_what_it_does():
    import argparse

    from qbot_runtime.tools import bench, bench_loop
    from qbot_runtime.tools.cli import _parser

    def parsers(p, path):
        yield path, p
        for a in p._actions:
            if isinstance(a, argparse._SubParsersAction):
                for name, sp in a.choices.items():
                    yield from parsers(sp, f"{path} {name}")

    options = [(path, a) for root, name in ((_parser(), "qbot"), (bench._parser(), "bench"),
                                             (bench_loop._parser(), "bench_loop"))
               for path, p in parsers(root, name) for a in p._actions
               if not isinstance(a, (argparse._HelpAction, argparse._SubParsersAction, argparse._VersionAction))]
    assert [(path, a.dest) for path, a in options if not a.help] == []
    # an option that is not required says its default (flags and positionals aside)
    unsaid = [(path, a.dest) for path, a in options
              if a.option_strings and not a.required and a.help != argparse.SUPPRESS and a.nargs != 0
              and "default" not in a.help]
    assert unsaid == []


def test_a_closed_pipe_ends_quietly():
    proc = subprocess.run(f"{sys.executable} -m qbot_runtime config-keys | head -1", shell=True,
                          capture_output=True, text=True)
    assert proc.stdout.count("\n") == 1 and "Traceback" not in proc.stderr and "BrokenPipe" not in proc.stderr


def test_preflight_on_a_scenario_file_says_so(capsys):
    assert main(["preflight", CASE1]) == 2
    assert "this is a scenario, not a robot file" in capsys.readouterr().err


def test_sim_refuses_what_no_simulator_runs_before_a_run(tmp_path, capsys):
    """Robot ids over 254 run in the batch world only, which writes no trial logs: qbot sim says so
    at once and writes nothing."""
    logs = tmp_path / "logs"
    assert main(["sim", CASE1, "--set", "robots.0.id=300", "--log", str(logs), *SHORT]) == 2
    err = capsys.readouterr().err
    assert "robots: robot ids over 254 run in the batch simulator only" in err and "Traceback" not in err
    assert not logs.exists()
    assert main(["sim", CASE1, "--set", "robots.0.id=300", *SHORT]) == 0  # without logs it runs


def test_plots_of_a_large_team_draw_it_as_one_line_and_pool_the_legends(tmp_path, monkeypatch):
    """Over LEGEND_MAX robots the figures keep no per-robot legend (one pooled inter-event
    histogram, at most LEGEND_MAX tick labels); the team's paths are one line a panel, with a
    gap (NaN) between robots. A three-robot team keeps its legends."""
    import matplotlib.figure

    from qbot_runtime.config.scenario import grid_team, load_scenario
    from qbot_runtime.tools import plots
    from sim_backend.runs import run_once

    hand = np.arange(2 * 3 * 2, dtype=float).reshape(2, 3, 2)
    x, y = plots._paths_with_gaps(hand)
    assert list(x[:3]) == [0.0, 2.0, 4.0] and np.isnan(x[3]) and list(y[4:7]) == [7.0, 9.0, 11.0]
    saved = {}
    real = matplotlib.figure.Figure.savefig

    def keep(fig, path, *a, **k):
        saved[Path(path).name] = fig
        return real(fig, path, *a, **k)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", keep)
    base = load_scenario(CONFIG / "paper_case1.yaml", ["particle_filter.particles=100", "sim.duration=0.2"])
    for n in (3, plots.LEGEND_MAX + 8):
        sc = base if n == 3 else grid_team(base, n, spacing=1.5)
        runs = [run_once(sc, s) for s in (1, 2)]
        saved.clear()
        plots.plot_runs(sc, runs, tmp_path)
        plots.plot_distributions(sc, runs, tmp_path)
        panel = saved["trajectories.png"].axes[0]
        paths = [ln for ln in panel.get_lines() if ln.get_linestyle() == "-"]
        assert len(paths) == 1 and np.isnan(paths[0].get_xdata()).sum() == n  # one artist, a gap a robot
        le_axes = saved["localisation_error.png"].axes
        hist = saved["inter_event_times.png"].axes[0]
        ticks = saved["le_distribution.png"].axes[0].get_xticklabels()
        if n == 3:
            assert all(ax.get_legend() is not None for ax in le_axes)
            assert len(hist.get_legend().get_texts()) == 3 and len(ticks) == 3
        else:
            assert all(ax.get_legend() is None for ax in le_axes)
            (text,) = hist.get_legend().get_texts()
            assert text.get_text().startswith(f"all {n} robots")
            assert len(ticks) <= plots.LEGEND_MAX
