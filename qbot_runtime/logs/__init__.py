"""Field-trial logs.

``trial_log``   the non-blocking MCAP writer (a writer thread, chunks closed and fsynced by time)
``channels``    what a robot writes, channel by channel, and the metadata (shared by ``qbot run``
                and the in-process simulator)
``log_reader``  reading, recovering a cut file, ``qbot log info``
``export``      ``qbot log export``: csv, parquet, tlog

Imports: everything below :mod:`qbot_runtime.runtime` (errors, config, comm, algorithm).
"""
