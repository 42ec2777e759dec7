"""Keep numba's on-disk cache honest for kernels that inline code from other modules.

numba caches a compiled function (``cache=True``) and reuses it while the source stamp of
the function's own file matches the one saved in the cache index. A kernel that inlines a
function of another module (the batch world's filters inline
:func:`qbot_runtime.algorithm.pf_kernels.weigh_row`, which inlines :mod:`qbot_runtime.algorithm.vmath`) would
then keep running the old code when only that other module changed.

:func:`bind_to_inlined`, called at the end of such a module, folds a hash of the inlined
modules' sources into the source stamp of every cached kernel of the module, so numba's own
check sees the change: the saved index no longer matches and the kernel is compiled again
(and saved under the new stamp). Because the stamp travels with each save, a process that
imported the old sources and compiles later saves under the old hash, which a process with
the new sources does not accept; and it works wherever numba keeps its cache
(``__pycache__``, ``NUMBA_CACHE_DIR``, the user cache of a read-only install).

It relies on one private attribute of numba's cache (``_cache._cache_file._source_stamp``,
numba 0.59 to 0.68); if a numba release renames it, the binding does nothing, which a test
notices.
"""

from __future__ import annotations

import hashlib
from pathlib import Path


def source_digest(paths: list[str | Path]) -> str:
    """A hash of the named source files (names and bytes); "" if one cannot be read."""
    h = hashlib.sha256()
    try:
        for p in paths:
            p = Path(p)
            h.update(p.name.encode())
            h.update(p.read_bytes())
    except OSError:
        return ""
    return h.hexdigest()


def bind_to_inlined(namespace: dict, inlined: list[str | Path]) -> int:
    """Make the cached kernels in ``namespace`` depend on the sources ``inlined``.

    Returns how many kernels were bound.
    """
    digest = source_digest(inlined)
    bound = 0
    for obj in list(namespace.values()):
        cache_file = getattr(getattr(obj, "_cache", None), "_cache_file", None)
        if cache_file is None or not hasattr(cache_file, "_source_stamp"):
            continue
        stamp = cache_file._source_stamp
        if isinstance(stamp, tuple) and len(stamp) == 3 and stamp[1] == "inlined":
            stamp = stamp[0]  # bound before (a reload): bind to the current sources
        cache_file._source_stamp = (stamp, "inlined", digest)
        bound += 1
    return bound
