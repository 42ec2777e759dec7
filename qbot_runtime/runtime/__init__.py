"""The robot's process: what sits between the algorithm and the devices.

``node``           a :class:`RobotCore` wired to its ports (sense, act, the radio budget)
``failsafe``       the RUN / HOLD / STOP machine and the watchdog thread
``loop``           the fixed-rate loop, its stage timer, the status line, real-time knobs
``reopen``         devices that fail are closed and reopened with back-off
``robot_runtime``  ``qbot run``: open, loop, supervise, log, close

Imports: everything below :mod:`qbot_runtime.tools`; ``drivers`` only by URL
(:mod:`qbot_runtime.device_url`). This ``__init__`` imports nothing, so that
``qbot_runtime.runtime.failsafe`` can be imported alone.
"""
