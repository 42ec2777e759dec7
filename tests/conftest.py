from pathlib import Path

import pytest

from qbot_runtime.config.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "config"


@pytest.fixture
def case1():
    return load_scenario(CONFIG / "paper_case1.yaml")


def short_case1(*extra):
    """Case 1 shortened for tests: fewer particles, a few seconds."""
    return load_scenario(CONFIG / "paper_case1.yaml",
                         ["particle_filter.particles=2000", "sim.duration=3.0", *extra])
