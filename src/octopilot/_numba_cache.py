"""Where numba keeps octopilot's compiled kernels.

numba's own cache sits beside each module and is invalidated only by that module's own
timestamp: a kernel that inlines ``collision.segment_free_nb`` keeps the old inlined code after
``collision.py`` changes (measured here: a stale RRT* kernel disagreed with its twin). It also
cannot write into a read-only site-packages. So, unless the user chose ``NUMBA_CACHE_DIR``,
kernels are cached in a user folder named after a digest of every octopilot source file and the
numba and Python versions: any change to any source gives a fresh cache.

LLVM optimises at level 1 unless the user set ``NUMBA_OPT``: measured on the test zone (A-F,
radius 0.4 m), thetastar, astar and the RRT* family plan as fast at level 1 as at numba's
default 3 (medians within run-to-run noise), and the first compile of ``plan`` takes about a
quarter less. The level is part of the cache folder's name.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import sys
import time
from pathlib import Path

_PACKAGE = Path(__file__).resolve().parent
#: caches of other source versions untouched for this long are removed
_STALE_S = 7 * 86400
#: LLVM's optimisation level for octopilot's kernels (see the module's docstring)
_OPT_LEVEL = 1


def _digest() -> str:
    import numba
    from numba.core import config

    h = hashlib.sha256(f"{numba.__version__} {sys.version} O{config.OPT!r}".encode())
    for p in sorted(_PACKAGE.rglob("*.py")):
        h.update(str(p.relative_to(_PACKAGE)).encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


def cache_root() -> Path:
    """``$OCTOPILOT_CACHE/numba`` (default ``~/.cache/octopilot/numba``)."""
    base = os.environ.get("OCTOPILOT_CACHE")
    return (Path(base) if base else Path.home() / ".cache" / "octopilot") / "numba"


def configure() -> None:
    """Point numba's cache at the digest folder, before any kernel is decorated."""
    from numba.core import config

    if "NUMBA_OPT" not in os.environ:
        setattr(config, "OPT", config._OptLevel(_OPT_LEVEL))  # noqa: B010 - read per compile
    if getattr(config, "CACHE_DIR", ""):  # the user's NUMBA_CACHE_DIR wins (set at import)
        return
    root = cache_root()
    target = root / _digest()
    try:
        target.mkdir(parents=True, exist_ok=True)
    except OSError:
        return  # no writable home: numba's default (beside the sources) still works
    setattr(config, "CACHE_DIR", str(target))  # noqa: B010 - numba sets it dynamically
    try:
        now = time.time()
        for old in root.iterdir():
            if old != target and old.is_dir() and now - old.stat().st_mtime > _STALE_S:
                shutil.rmtree(old, ignore_errors=True)
        os.utime(target)
    except OSError:
        pass
