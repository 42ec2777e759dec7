"""The collapse detector: a cloud the team contradicts is re-seeded about the team's estimate."""

import numpy as np
import pytest

from sim_backend.inprocess.world import World

from .conftest import short_case1


def _collapse(pf, where):
    """Every particle of ``pf`` within 5 mm of ``where``: a filter that converged on the wrong place."""
    pf._p[0][:] = where[0] + pf.rng.normal(0.0, 0.005, pf.n)
    pf._p[1][:] = where[1] + pf.rng.normal(0.0, 0.005, pf.n)
    pf.log_w.fill(0.0)
    pf.weights.fill(1.0 / pf.n)


@pytest.mark.parametrize("reseed_after", [100, 0])
def test_a_cloud_collapsed_off_the_source_is_reseeded_and_the_team_is_not_dragged(reseed_after):
    sc = short_case1("particle_filter.particles=1000", "sim.duration=9",
                     f"particle_filter.reseed_after={reseed_after}")
    w = World(sc, 1)
    src = np.asarray(sc.source)
    dt = sc.sim.dt
    for k in range(int(round(9.0 / dt))):
        if k == int(round(7.0 / dt)):  # the team has converged near the source by now
            _collapse(w.nodes[1].core.pf, src + (1.5, 0.0))
        outs = w.step()
    own = [float(np.hypot(*(np.asarray(o.estimate) - src))) for o in outs]
    fused = [float(np.hypot(*(np.asarray(o.fused) - src))) for o in outs]
    reseeds = [nd.core.pf.reseeds for nd in w.nodes]
    # the gate keeps the collapsed estimate out of every robot's fusion, detector or not
    assert max(fused) < 0.3, fused
    if reseed_after:
        assert reseeds[1] >= 1 and reseeds[0] == reseeds[2] == 0, reseeds
        assert own[1] < 0.3, own  # robot 2's own filter is back near the source
    else:
        assert reseeds == [0, 0, 0] and own[1] > 1.0, own  # without it, it stays where it collapsed


def test_the_before_after_figure_traces_the_same_run(tmp_path):
    from qbot_runtime.tools.figures import collapse_figure, trace

    sc = short_case1("particle_filter.particles=300", "sim.duration=0.6")
    tr = trace(sc, 30, every=0.1)
    assert len(tr["t"]) == 6 and tr["own"].shape == tr["fused"].shape == tr["spread"].shape == (6, 3)
    res = World(sc, 30).run()
    np.testing.assert_allclose(tr["fused"][-1], res.le, rtol=0, atol=1e-12)  # the same run as qbot sim's
    png = collapse_figure(tmp_path / "f.png", overrides=("particle_filter.particles=300", "sim.duration=0.3"))
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_figure_tool_gives_one_line_for_a_bad_key(tmp_path, capsys):
    from qbot_runtime.tools.figures import main

    assert main(["collapse", str(tmp_path / "f.png"), "--set", "particle_filter.partikles=3"]) == 2
    err = capsys.readouterr().err
    assert "unknown key 'partikles'" in err and "Traceback" not in err and err.count("\n") == 1
    assert not (tmp_path / "f.png").exists()
