"""Configuration: the strict YAML schema, the scenario and its sections, robot files, limits.

``schema``      YAML data into frozen dataclasses: types, checks, one error naming file and key
``scenario``    every section of a scenario (the paper's parameters and our readings of it)
``robot_file``  one robot's file: its id, its scenario, its device URLs, its signing key
``limits``      what fits on this machine (memory for the particle filters)

Imports: :mod:`qbot_runtime.errors` only. ``from qbot_runtime.config import Scenario`` (and
every other name of ``scenario``) keeps working for code written before the packages.
"""


def __getattr__(name):
    # lazily, so that importing a submodule (config.schema) never imports the scenario first
    from . import scenario

    try:
        return getattr(scenario, name)
    except AttributeError:
        raise AttributeError(f"module 'qbot_runtime.config' has no attribute {name!r}") from None
