"""Byte-level emulators of the real devices, for the drivers' tests, ``qbot emulate`` and ``qbot sil``.

``pty_device`` (a serial device on a pseudo-terminal), ``xbee_emulator`` (modules and their
shared air), ``natnet_server`` (Motive on loopback), ``create_emulator``, ``kobuki_emulator``,
``signal_emulator``; ``realtime`` (the world of bodies integrated against the wall clock behind
them) and ``emulate`` (every emulator of a team and the robot files that name them).
"""
