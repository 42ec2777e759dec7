"""Simulated hardware behind the runtime's ports, and the simulated world.

``dynamics``    the Qbot of eq. (1) (shared by every simulation below)
``inprocess/``  the lock-step world: simulated devices and :class:`World` (one RobotCore per
                robot), seeded runs of a scenario
``batch/``      :class:`BatchWorld`: every robot in arrays, the same algorithm in compiled
                kernels, its rows shared by helper threads
``emulators/``  byte-level emulators of the real devices on ptys and loopback UDP (XBee and
                its air, NatNet server, Create, Kobuki, signal module), the wall-clock world
                behind them and ``qbot emulate``

Imports :mod:`qbot_runtime`, never :mod:`drivers`; ``emulators`` never import
``inprocess`` or ``batch`` (``tests/test_layering.py``).
"""
