"""qbot-runtime: the robot's brain for multi-robot signal source localisation.

Implements Pan, Lu, Yin and Zhang (2018), *Signal Source Localization of Multiple Robots
Using an Event-Triggered Communication Scheme*: a particle filter on signal-strength
readings (eqs. 10-15), a virtual leader (8, 32), a second-order consensus controller with
formation offsets (18, 35), an event-triggered broadcast rule (16, 17) and the hand-position
transform to wheel torques (1-7).

Layers, lowest first; a layer imports only from the layers before it (``tests/test_layering.py``):

==============  =====================================================================
``errors``      the typed errors; ``ports``: the abstract I/O the runtime talks to; ``clocks``;
``device_url``  devices named by URL, drivers found lazily; ``registry``: backends by name
``config/``     the strict YAML schema, the scenario's sections, robot files, limits
``comm/``       what goes on the air: packets, the signed MAVLink codec and its dialect,
                the neighbour table, XBee API frames
``algorithm/``  the paper, one module per part, and the compiled filter kernels
``logs/``       trial logs: the MCAP writer, the channels a robot writes, reading and export
``runtime/``    the robot's process: node, failsafe, loop, device reopening, ``qbot run``
``tools/``      the command line and what it runs: sim, sil, bench, sweep, preflight, replay, report
==============  =====================================================================

The package never imports ``drivers`` or ``sim_backend`` at module level: it finds them by
name (``device_url``, ``registry``).
"""

__version__ = "0.1.0"
