"""The in-process, lock-step simulation: simulated devices behind the ports and :class:`World`.

``devices``  mocap, signal sensor, motor base and radio channel on a simulated clock
``world``    n robots stepped at dt with their failsafes; seeded runs of a scenario
"""
