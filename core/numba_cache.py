"""numba's disk cache keyed on every source file a kernel compiles in: the one module that uses numba internals.

numba stamps a kernel's cache with its own file's modification time and size only, so a kernel that inlines
functions (or freezes constants) from other modules keeps loading its old machine code after one of those is
edited: the plant's kernels ran an old damper step that way. ``tie_cache_to_sources`` sets the stamp to a hash
over all the sources, so any edit recompiles. numba has no public hook for this: the stamp is the cache file
object's ``_source_stamp`` (``numba.core.caching.IndexDataCacheFile``) on the dispatcher's ``_cache``, as of the
numba pinned in pyproject.toml (``NUMBA_HOOK_VERSION``). tests/unit/test_numba_cache.py fails when that pin or
the hook changes; at run time a kernel without the hook keeps numba's own key and a warning says so.
"""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Iterable
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

from core.errors import UsageError

if TYPE_CHECKING:
    from numba.core.caching import IndexDataCacheFile

log = logging.getLogger("quakeloop.numba_cache")

#: the numba release whose cache internals this module was checked against
NUMBA_HOOK_VERSION = "0.68.1"


def _cache_file(kernel: object) -> IndexDataCacheFile | None:
    """The dispatcher's cache file object carrying the source stamp, or None (no cache=True, or another numba)."""
    cache_file = getattr(getattr(kernel, "_cache", None), "_cache_file", None)
    return cache_file if cache_file is not None and hasattr(cache_file, "_source_stamp") else None


def sources_digest(modules: Iterable[ModuleType]) -> bytes:
    """sha256 over the modules' source files, in order."""
    return hashlib.sha256(b"".join(Path(_source_file(m)).read_bytes() for m in modules)).digest()


def _source_file(module: ModuleType) -> str:
    """A module's source file (a namespace package or a built-in module has none to key a cache on)."""
    if module.__file__ is None:
        raise UsageError(f"numba cache: module {module.__name__} has no source file to key a kernel cache on")
    return module.__file__


def tie_cache_to_sources(kernels: Iterable[object], modules: Iterable[ModuleType]) -> bytes:
    """Key the disk cache of each kernel (a ``numba.njit(cache=True)`` dispatcher) on every module's source."""
    digest = sources_digest(modules)
    for kernel in kernels:
        cache_file = _cache_file(kernel)
        if cache_file is None:
            log.warning("numba cache of %s keyed on its own file only (numba's cache internals changed: "
                        "see core/numba_cache.py)", getattr(kernel, "__name__", kernel))
            continue
        cache_file._source_stamp = digest  # noqa: SLF001 - the one use of numba's internals, pinned above
    return digest


def source_stamp(kernel: object) -> object:
    """The stamp a kernel's cache is keyed on now (what the test checks), or None without the hook."""
    cache_file = _cache_file(kernel)
    return None if cache_file is None else cache_file._source_stamp  # noqa: SLF001
