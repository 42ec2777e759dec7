"""Keep numba's on-disk cache honest for kernels that inline code from other modules.

numba caches a compiled function next to its source (``__pycache__/<module>.<function>-
<line>.pyXY.nbi`` and ``.nbc``) and reuses it while that one source file is unchanged. A
kernel that inlines a function of another module (the batch world's filters inline
:func:`qbot_runtime.pf_kernels.weigh_row`, which inlines :mod:`qbot_runtime.vmath`) is not
recompiled when only that other module changes: it silently runs the old code.

:func:`invalidate_stale` is called by such a module at import, before any kernel runs: it
hashes the source of the modules it inlines and, when the hash differs from the one stored
beside the cache, deletes the module's cache files so numba compiles afresh. A read-only
install (numba then caches elsewhere) is left alone: its sources do not change.
"""

from __future__ import annotations

import hashlib
from pathlib import Path


def _digest(paths: list[Path]) -> str:
    h = hashlib.sha256()
    for p in paths:
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return h.hexdigest()


def invalidate_stale(module_file: str, inlined: list[str]) -> bool:
    """Drop ``module_file``'s numba cache if a module it inlines changed; True if dropped.

    ``inlined`` are the source files whose code the module's cached kernels inline.
    """
    module = Path(module_file)
    cache = module.parent / "__pycache__"
    stamp = cache / f"{module.stem}.inlined.sha256"
    try:
        digest = _digest([Path(p) for p in inlined])
        if stamp.exists() and stamp.read_text().strip() == digest:
            return False
        stale = [p for pattern in (f"{module.stem}.*.nbi", f"{module.stem}.*.nbc") for p in cache.glob(pattern)]
        for p in stale:
            p.unlink()
        cache.mkdir(exist_ok=True)
        stamp.write_text(digest + "\n")
        return bool(stale)
    except OSError:  # a read-only install: nothing here changes
        return False
