"""The benchmark suite (shape of its output, never its speed) and parameter sweeps.

Sweeps run a tiny case-1 grid locally (in process and on a process pool) and on a
dask.distributed LocalCluster bound to 127.0.0.1; every executor must give the same numbers
for the same seeds, and an interrupted sweep must resume from its results file.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from qbot_runtime.tools.bench import (BenchPlan, SilCase, format_bench, format_sil_table, plan_from_options,
                                run_benchmarks)
from qbot_runtime.errors import ConfigError
from qbot_runtime.tools.sweep import (RESULTS_FILE, format_sweep, load_results, parse_grid, rows_to_data,
                                plan_sweep, run_sweep, split_values)

ROOT = Path(__file__).resolve().parents[1]
CASE1 = ROOT / "config" / "paper_case1.yaml"

#: a very short case 1: 3 robots, 150 particles, 0.15 s (150 ticks)
TINY = ["particle_filter.particles=150", "sim.duration=0.15", "sim.record_every=0.05"]
GRID = {"trigger.floor": ["0.5", "2.0"], "consensus.alpha": ["17"]}

TINY_SIZES = ["pf_particles=64,256", "pf_calls=20", "min_calls=10", "step_particles=128", "step_calls=20",
              "baseline_particles=128", "baseline_calls=10", "warmup_calls=3",
              "sil=2x64x0.005,3x64x0.005", "scale=5x64x0.005", "sweep_duration=0.005",
              "sil_warmup_steps=2"]


def _positive_finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0


# -- benchmarks ----------------------------------------------------------------------------
def _check_bench_doc(doc: dict, pf_sizes, robot_counts, scale=()):
    for key in ("pf_us_p50", "pf_us_p99"):
        assert sorted(doc[key], key=int) == [str(n) for n in pf_sizes]
        assert all(_positive_finite(v) for v in doc[key].values()), doc[key]
    for key in ("step_us_p50", "step_us_p99", "baseline_us_p50", "baseline_us_p99",
                "baseline_pf_us_p50", "speedup_vs_baseline", "rss_floor_mb",
                "step_counter_us_p50", "step_counter_us_p99", "baseline_pf_counter_us_p50",
                "speedup_counter_vs_baseline"):
        assert _positive_finite(doc[key]), (key, doc[key])
    assert doc["speedup_vs_baseline"] == pytest.approx(doc["baseline_us_p50"] / doc["baseline_pf_us_p50"])
    assert doc["speedup_counter_vs_baseline"] == pytest.approx(doc["baseline_us_p50"] / doc["baseline_pf_counter_us_p50"])
    # the step's stages, in order, each a share of the step: their mean times add up to at most its mean
    assert list(doc["step_stages"]) == ["estimation", "trigger", "control"]
    assert all(_positive_finite(st["mean_us"]) and st["p50_us"] <= st["p99_us"] for st in doc["step_stages"].values())
    assert sum(st["p50_us"] for st in doc["step_stages"].values()) <= doc["step_us_p99"]
    assert "world" in doc["sil_rtf"]
    for backend, per_count in doc["sil_rtf"].items():
        # the scale cases (larger teams) run on the one-thread batch world only
        extra = [c.robots for c in scale] if backend == "batch_world_1core" else []
        assert sorted(per_count, key=int) == [str(r) for r in sorted(robot_counts + extra)]
        assert all(_positive_finite(v) for v in per_count.values())
        assert all(_positive_finite(v) for v in doc["sil_us_per_tick"][backend].values())
    assert len(doc["sil_cases"]) == len(robot_counts) * len(doc["sil_rtf"]) + len(scale) * ("batch_world_1core" in doc["sil_rtf"])
    for case in doc["sil_cases"]:  # each says how many threads it ran on, and why
        assert 1 <= case["threads_used"] <= case["threads"] and case["thread_note"].startswith(f"{case['threads_used']} thread")
    if "batch_world" in doc["sil_rtf"]:  # case 1 in every core's process at once
        sw = doc["sweep"]
        assert sw["processes"] == doc["machine"]["cores_usable"] == len(sw["rtf_each"])
        assert all(_positive_finite(v) for v in sw["rtf_each"])
        assert sw["sim_s_per_wall_s"] == pytest.approx(sum(sw["rtf_each"]))
    lin = doc["sil_linearity"]
    if "batch_world_1core" in doc["sil_rtf"]:
        per = lin["ns_per_robot_particle"]
        assert all(_positive_finite(v) for v in per.values()) and len(per) >= 2
        assert lin["largest_over_smallest"] == pytest.approx(per[str(lin["largest_robots"])] / per[str(lin["smallest_robots"])])
    for case in doc["sil_cases"]:
        assert case["steps"] >= 1 and case["sim_s"] == pytest.approx(case["steps"] * case["dt"])
        assert case["rtf"] == pytest.approx(case["sim_s"] / case["wall_s"])
    names = set(doc["peak_rss_mb"])
    assert {f"pf_{n}" for n in pf_sizes} <= names
    assert any(n.startswith("step_") for n in names) and any(n.startswith("baseline_") for n in names)
    assert sum(n.startswith("sil_") for n in names) == len(doc["sil_cases"])
    assert all(_positive_finite(v) for v in doc["peak_rss_mb"].values())
    m = doc["machine"]
    assert m["cpu"] and m["cores"] >= 1 and m["python"] and m["numpy"]
    assert isinstance(m["numba_used"], bool) and (m["numba"] is not None) == m["numba_used"]


def test_quick_benchmarks_as_plain_python_give_every_key(tmp_path):
    out = tmp_path / "bench.json"
    plots = tmp_path / "plots"
    cmd = [sys.executable, "-m", "qbot_runtime.tools.bench", "--quick", "--json", str(out), "--plot", str(plots),
           *[a for s in TINY_SIZES for a in ("--sizes", s)]]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(out.read_text())
    assert doc["quick"] is True
    _check_bench_doc(doc, [64, 256], [2, 3], scale=[SilCase(5, 64, 0.005)])
    png = plots / "sil_cost.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "speed-up" in proc.stdout and "sim s/wall s" in proc.stdout


def test_run_benchmarks_in_process_api_and_report():
    plan = BenchPlan(pf_particles=(50,), pf_calls=10, min_calls=5, step_particles=64, step_calls=10,
                     baseline_particles=64, baseline_calls=5, warmup_calls=2,
                     sil=(SilCase(1, 32, 0.003),), sil_warmup_steps=0, backends=("world",))
    seen = []
    doc = run_benchmarks(quick=True, progress=seen.append, plan=plan)
    _check_bench_doc(doc, [50], [1])
    assert seen[0] == "floor" and "pf_50" in seen and "sil_world_1x32" in seen
    text = format_bench(doc)
    assert "N = 50" in text and "world" in text
    assert format_sil_table(doc["sil_cases"]).splitlines()[1].split()[:3] == ["world", "1", "32"]
    json.dumps(doc)  # the document is plain JSON


def test_the_sweep_prediction_is_rounds_of_runs_at_the_measured_rate():
    from qbot_runtime.tools.bench import predict_sweep_s
    from qbot_runtime.tools.sweep import predict_from_bench

    doc = {"sweep": {"processes": 2, "sim_s_per_wall_s": 5.0, "rtf_each": [2.5, 2.5], "build_s": 0.5,
                     "rtf_alone": 4.0}}
    # 2 workers on 2 cores: each run 0.5 + 20 / 2.5 = 8.5 s, 10 runs in 5 rounds
    assert predict_sweep_s(doc, 10, 20.0, 2) == pytest.approx(5 * 8.5)
    assert predict_sweep_s(doc, 11, 20.0, 2) == pytest.approx(6 * 8.5)  # a last round of one run
    # one worker has a core to spare: it runs at the rate alone, 0.5 + 20 / 4
    assert predict_sweep_s(doc, 3, 20.0, 1) == pytest.approx(3 * 5.5)
    # four workers share two cores: each run takes twice as long, two rounds
    assert predict_sweep_s(doc, 8, 20.0, 4) == pytest.approx(2 * 17.0)
    assert predict_sweep_s({}, 8, 20.0, 2) is None and predict_sweep_s(doc, 0, 20.0, 2) is None
    stats = {"ran": 10, "runs": 10, "wall_s": 51.0, "workers": 2, "sim_s": [20.0] * 10, "sizes": [(3, 10000)]}
    line = predict_from_bench(stats, doc)
    assert "42.5 s for 10 runs on 2 workers" in line and "1.20x the prediction" in line and "other sizes" not in line
    assert "other sizes" in predict_from_bench({**stats, "sizes": [(3, 150)]}, doc)
    assert "no sweep measurement" in predict_from_bench(stats, {})


def test_bench_sizes_are_checked():
    plan = plan_from_options(True, ["pf_particles=10,20", "sil=4x100x0.01"])
    assert plan.pf_particles == (10, 20) and plan.sil == (SilCase(4, 100, 0.01),)
    assert plan.pf_calls == BenchPlan.quick().pf_calls
    with pytest.raises(ConfigError, match="NAME=VALUE"):
        plan_from_options(False, ["particles=10"])
    with pytest.raises(ConfigError, match="pf_calls"):
        plan_from_options(False, ["pf_calls=ten"])
    with pytest.raises(ConfigError, match="sil"):
        plan_from_options(False, ["sil=3x100"])
    with pytest.raises(ConfigError, match="backends"):
        plan_from_options(False, ["backends=world,gpu"])
    with pytest.raises(ConfigError):
        run_benchmarks(plan=BenchPlan(pf_particles=(0,)))


# -- sweeps ----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def reference():
    """The tiny sweep run in this process, one run after the other."""
    return run_sweep(CASE1, GRID, runs=2, seed=7, jobs=1, overrides=TINY)


def _numbers(rows):
    return [(r.label, r.seeds, [(s.id, s.fre_mean, s.fre_std, s.le_mean, s.le_std) for s in r.robots])
            for r in rows]


def test_tiny_sweep_rows(reference):
    rows = reference
    assert [r.combo for r in rows] == [{"trigger.floor": "0.5", "consensus.alpha": "17"},
                                       {"trigger.floor": "2.0", "consensus.alpha": "17"}]
    assert all(r.runs == 2 and r.seeds == [7, 8] for r in rows)
    for r in rows:
        assert [s.id for s in r.robots] == [1, 2, 3]
        assert all(0.0 < s.fre_mean <= 100.0 and s.fre_std >= 0.0 for s in r.robots)
        assert all(math.isfinite(s.le_mean) and s.le_mean >= 0.0 for s in r.robots)
    # a lower trigger floor fires more often: the grid value really reached the runs
    assert sum(s.fre_mean for s in rows[0].robots) > sum(s.fre_mean for s in rows[1].robots)
    table = format_sweep(rows).splitlines()
    assert len(table) == 3
    assert table[0].split()[:3] == ["trigger.floor", "consensus.alpha", "runs"] and "LE_3" in table[0]
    assert table[1].split()[:3] == ["0.5", "17", "2"] and table[2].split()[:3] == ["2.0", "17", "2"]
    assert json.loads(json.dumps(rows_to_data(rows)))[1]["combo"]["trigger.floor"] == "2.0"
    assert all(r.run_wall_s > 0 for r in rows) and table[0].split()[3] == "s/run"


def test_sweep_reports_its_cost_and_a_resumed_one_says_nothing_ran(tmp_path):
    from qbot_runtime.tools.sweep import format_cost

    stats = {}
    rows = run_sweep(CASE1, GRID, runs=1, seed=3, jobs=1, overrides=TINY, out_dir=tmp_path, stats=stats)
    assert stats["runs"] == stats["ran"] == 2 and stats["wall_s"] > 0
    # per hour from this call's wall time; per run from the workers' own run times
    assert stats["runs_per_hour"] == pytest.approx(3600 * 2 / stats["wall_s"])
    assert stats["cost_per_run_s"] == pytest.approx(sum(r.run_wall_s for r in rows) / 2)
    assert stats["cost_per_run_s"] <= stats["wall_s"] / 2 + 1e-9  # one job: the runs fill the wall time
    line = format_cost(stats, "1 jobs")
    assert "2 runs in" in line and "runs per hour" in line and "s of a worker per run" in line
    again = {}
    run_sweep(CASE1, GRID, runs=1, seed=3, jobs=1, overrides=TINY, out_dir=tmp_path, stats=again)
    assert again["ran"] == 0 and again["runs_per_hour"] is None
    assert "nothing ran" in format_cost(again)


def test_process_pool_gives_identical_numbers_and_survives_an_interrupt(reference, tmp_path):
    def stop(done, total, rec):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_sweep(CASE1, GRID, runs=2, seed=7, jobs=2, overrides=TINY, out_dir=tmp_path, progress=stop)
    first = load_results(tmp_path)
    assert len(first) == 1
    rerun = []
    rows = run_sweep(CASE1, GRID, runs=2, seed=7, jobs=2, overrides=TINY, out_dir=tmp_path,
                     progress=lambda done, total, rec: rerun.append((rec["label"], rec["seed"])))
    assert len(rerun) == 3 and not set(rerun) & set(first)
    assert _numbers(rows) == _numbers(reference)
    recs = load_results(tmp_path)
    assert sorted(recs) == sorted((r.label, s) for r in reference for s in (7, 8))


def test_dask_local_cluster_gives_identical_numbers(reference, tmp_path):
    import distributed  # in the test extra: this test always runs
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False, protocol="tcp",
                                  host="127.0.0.1", dashboard_address=None) as cluster:
        address = cluster.scheduler_address
        assert address.startswith("tcp://127.0.0.1:")
        seen = []
        rows = run_sweep(CASE1, GRID, runs=2, seed=7, scheduler=address, overrides=TINY, out_dir=tmp_path,
                         progress=lambda done, total, rec: seen.append((done, total)))
    assert _numbers(rows) == _numbers(reference)
    assert sorted(seen) == [(1, 4), (2, 4), (3, 4), (4, 4)]
    assert len(load_results(tmp_path)) == 4


def test_interrupted_sweep_resumes_without_rerunning(reference, tmp_path):
    finished = []

    def stop_after_two(done, total, rec):
        finished.append((rec["label"], rec["seed"]))
        if done == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_sweep(CASE1, GRID, runs=2, seed=7, jobs=1, overrides=TINY, out_dir=tmp_path,
                  progress=stop_after_two)
    assert sorted(load_results(tmp_path)) == sorted(finished) and len(finished) == 2
    # a kill in the middle of a write leaves half a line: it is ignored
    with open(tmp_path / RESULTS_FILE, "a") as f:
        f.write('{"label": "trigger.floor=2.0 consensus.alpha=17", "seed": 8, "fr')
    rerun = []
    rows = run_sweep(CASE1, GRID, runs=2, seed=7, jobs=1, overrides=TINY, out_dir=tmp_path,
                     progress=lambda done, total, rec: rerun.append((done, total, rec["label"], rec["seed"])))
    assert [(d, t) for d, t, _, _ in rerun] == [(3, 4), (4, 4)]
    assert not {(lb, s) for _, _, lb, s in rerun} & set(finished)
    assert _numbers(rows) == _numbers(reference)
    lines = (tmp_path / RESULTS_FILE).read_text().splitlines()
    assert len(lines) == 5 and sum(1 for ln in lines if ln.endswith("}")) == 4
    # everything is there now: a third start runs nothing and gives the same rows
    again = run_sweep(CASE1, GRID, runs=2, seed=7, jobs=1, overrides=TINY, out_dir=tmp_path,
                      progress=lambda *a: pytest.fail("nothing should run"))
    assert _numbers(again) == _numbers(reference)


def test_results_of_another_scenario_are_refused(reference, tmp_path):
    run_sweep(CASE1, {"trigger.floor": ["0.5"]}, runs=1, seed=7, jobs=1, overrides=TINY, out_dir=tmp_path)
    before = (tmp_path / RESULTS_FILE).read_text()
    with pytest.raises(ConfigError, match="different scenario"):
        run_sweep(CASE1, {"trigger.floor": ["0.5"]}, runs=1, seed=7, jobs=1,
                  overrides=[*TINY, "consensus.beta=30"], out_dir=tmp_path)
    assert (tmp_path / RESULTS_FILE).read_text() == before


def test_bad_grid_is_a_config_error_before_anything_runs(tmp_path):
    with pytest.raises(ConfigError, match="unknown key 'flor'") as info:
        run_sweep(CASE1, {"trigger.floor": ["1"], "trigger.flor": ["1", "2"]}, runs=1, jobs=1,
                  overrides=TINY, out_dir=tmp_path)
    assert info.value.key == "trigger.flor"
    with pytest.raises(ConfigError, match="particles"):
        run_sweep(CASE1, {"particle_filter.particles": ["100", "-1"]}, runs=1, jobs=1, out_dir=tmp_path)
    with pytest.raises(ConfigError, match="--runs"):
        run_sweep(CASE1, GRID, runs=0)
    with pytest.raises(ConfigError, match="--jobs"):
        run_sweep(CASE1, GRID, runs=1, jobs=0)
    with pytest.raises(ConfigError, match="non-empty list"):
        run_sweep(CASE1, {"trigger.floor": []}, runs=1)
    assert not (tmp_path / RESULTS_FILE).exists()


def test_parse_grid():
    assert parse_grid(["trigger.floor=0.5,1", "robots.0.position=[1,2],[3.5, 4]"]) == {
        "trigger.floor": ["0.5", "1"], "robots.0.position": ["[1,2]", "[3.5, 4]"]}
    assert split_values("a,{b: 1, c: 2}") == ["a", "{b: 1, c: 2}"]
    for bad in (["trigger.floor"], ["trigger.floor=1,,2"], ["=1"], ["a=1", "a=2"]):
        with pytest.raises(ConfigError):
            parse_grid(bad)


def _record(k: int) -> dict:
    return {"label": f"trigger.floor={k}", "combo": {"trigger.floor": str(k)}, "seed": k,
            "scenario": "0123456789abcdef", "ids": [1, 2], "fre": [1.5 + k, 2.0], "le": [0.25, float(k)],
            "events": [3, 4], "samples": [100, 100], "wall_s": 0.5}


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(chunks=st.lists(st.one_of(st.integers(0, 9), st.binary(max_size=40),
                                 st.tuples(st.integers(0, 9), st.integers(1, 60))), max_size=12))
def test_results_reader_drops_garbage_and_keeps_complete_records(tmp_path_factory, chunks):
    """Random bytes and truncated records never raise; every complete record is delivered."""
    out = tmp_path_factory.mktemp("res")
    lines, expect = [], {}
    for c in chunks:
        if isinstance(c, int):  # a complete record
            rec = _record(c)
            lines.append(json.dumps(rec).encode())
            expect[(rec["label"], rec["seed"])] = rec
        elif isinstance(c, tuple):  # a record cut short by a kill
            k, cut = c
            lines.append(json.dumps(_record(k)).encode()[:cut])
        else:
            lines.append(c.replace(b"\n", b" "))
    (out / RESULTS_FILE).write_bytes(b"\n".join(lines))
    got = load_results(out)
    for key, rec in expect.items():
        assert got[key] == rec
    assert all(isinstance(k[0], str) and isinstance(k[1], int) for k in got)


def test_a_sweep_refuses_a_combination_no_simulator_runs_before_any_run():
    """Ids over 254 run in the batch world only; a grid value it does not model (a Kalman
    estimator) is found when the sweep is planned, with the combination named, not in a worker."""
    plan_sweep(CASE1, {"estimator.mode": ["direct"]}, 1, overrides=["robots.0.id=300"])  # this one runs
    with pytest.raises(ConfigError, match=r"paper_case1.yaml \[estimator.mode=kalman\]: robots: robot ids over 254"):
        plan_sweep(CASE1, {"estimator.mode": ["direct", "kalman"]}, 1, overrides=["robots.0.id=300"])


def test_the_sizes_of_sil_cases_are_checked_against_the_simulators():
    with pytest.raises(ConfigError, match=r"sil: SIL case of 300 robots: at most 254 \(World puts"):
        plan_from_options(sizes=["sil=300x100x0.01"])
    assert plan_from_options(sizes=["sil=300x100x0.01", "backends=batch_world"]).sil[0].robots == 300
    with pytest.raises(ConfigError, match=r"scale: SIL case of 1001 robots: at most 1000"):
        plan_from_options(sizes=["scale=1001x100x0.01"])
