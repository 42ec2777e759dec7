"""The command line and what it runs.

``cli`` (the ``qbot`` command), ``sweep``, ``bench`` and ``bench_loop`` (benchmarks), ``sil``
(rehearsals), ``preflight``, ``replay``, ``report``, ``plots``.

Imports: anything of :mod:`qbot_runtime`; the simulator and the emulators only by name
(:mod:`qbot_runtime.registry`), so ``qbot run`` on a robot never loads them.
"""
