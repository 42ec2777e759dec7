"""What goes on the air between robots.

``packets``          the state a robot broadcasts (:class:`StateMessage`)
``mavlink_codec``    signed MAVLink 2 frames of the project's dialect (``dialects/qbot.xml``):
                     checks, freshness, identity
``neighbour_table``  who this robot hears: last state, age, losses
``xbee_frames``      XBee API frames (the codec a driver and its emulator share)

Imports: :mod:`qbot_runtime.errors`, :mod:`qbot_runtime.config`.
"""
