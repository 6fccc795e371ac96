"""core/numba_cache: the one use of numba's internals keys every cached kernel on all the sources it compiles in.

Fails loudly when numba moves away from the release the hook was checked against, or the hook itself changes
(then: check numba.core.caching, update core/numba_cache.py and NUMBA_HOOK_VERSION together).
"""

from __future__ import annotations

import numba
import pytest

from core import numba_cache
from core.numba_cache import NUMBA_HOOK_VERSION, source_stamp, sources_digest


def test_numba_is_the_release_the_hook_was_checked_against() -> None:
    assert numba.__version__ == NUMBA_HOOK_VERSION, (
        f"numba {numba.__version__} installed, core/numba_cache.py checked against {NUMBA_HOOK_VERSION}: "
        "check that Dispatcher._cache._cache_file._source_stamp still keys the disk cache, then update the pin")


def test_the_hook_still_keys_the_cache() -> None:
    """A fresh cache=True kernel has the attribute, and the stamp set there is the one numba's index compares."""
    from numba.core.caching import IndexDataCacheFile

    @numba.njit(cache=True)
    def probe(x: float) -> float:
        return x + 1.0

    assert numba_cache._cache_file(probe) is not None
    assert "_source_stamp" in IndexDataCacheFile.__init__.__code__.co_names
    assert "_source_stamp" in IndexDataCacheFile._load_index.__code__.co_names  # where a stale index is refused


@pytest.mark.parametrize(("module", "kernels", "sources"), [
    ("sim_plant.plant", "KERNELS", "KERNEL_SOURCES"),
    ("runtime.fused_tick", None, "KERNEL_SOURCES"),
])
def test_every_kernel_is_keyed_on_all_its_sources(module: str, kernels: str | None, sources: str) -> None:
    import importlib

    mod = importlib.import_module(module)
    expected = sources_digest(getattr(mod, sources))
    for kernel in getattr(mod, kernels) if kernels else (mod.tick_kernel,):
        assert source_stamp(kernel) == expected, kernel


def test_the_reader_and_writer_kernels_are_keyed_on_the_codec_too() -> None:
    import sys

    from core import array_table
    from drivers import codec, frame_kernel

    expected = sources_digest((sys.modules["drivers.frame_kernel"], codec, array_table))
    assert source_stamp(frame_kernel.accept_records) == expected
    assert source_stamp(frame_kernel.encode_commands) == expected


def test_a_kernel_without_the_hook_is_left_as_it_is_and_said(caplog: pytest.LogCaptureFixture) -> None:
    def plain() -> None:
        return None

    numba_cache.tie_cache_to_sources((plain,), (numba_cache,))
    assert "keyed on its own file only" in caplog.text and source_stamp(plain) is None
