"""The batch world: every robot of a scenario in arrays, stepped by compiled kernels.

``batch_world``    :class:`BatchWorld`, the same numbers as :class:`World` for the scenarios it supports
``batch_kernels``  the numba kernels of one tick (filters, links, trigger, control, dynamics)
``row_threads``    the particle-filter rows shared between the caller and helper threads
"""
