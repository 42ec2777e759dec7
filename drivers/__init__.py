"""Real hardware behind the runtime's ports.

``xbee`` and ``udp_radio`` (radios), ``natnet`` with ``natnet_protocol`` (OptiTrack mocap),
``serial_sensor`` (the signal module), ``base_model`` with ``create`` and ``kobuki`` (the
motor bases: torques to wheel speeds, the serial links), ``base_guard`` (the process that
owns a base's port and stops its wheels when ``qbot run`` goes silent), ``serial_link``
(opening a serial port the same way everywhere).

Drivers import :mod:`qbot_runtime` (its ports, config sections, codecs and errors), never
:mod:`sim_backend`. The runtime finds them by URL scheme: :data:`qbot_runtime.device_url.SCHEMES`,
extendable through the entry-point group ``qbot_runtime.devices``.
"""
