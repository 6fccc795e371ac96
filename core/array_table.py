"""Many arrays handed to one compiled call as a single table of raw addresses and shapes.

numba's dispatcher types and unboxes every array argument on every call: ~0.15-0.2 us each here, so a
tick kernel taking its ~45 arrays (sensor tables and state, the FIS's 25 arrays, the guard's, the command
layout) one by one would spend ~10 us a tick before doing anything. An ``ArrayTable`` holds the arrays
(they stay alive as long as it does, and none of them may be resized or replaced) and one int64 array of
``(address, shape...)`` rows; compiled code rebuilds each view with ``numba.carray`` from its row, a struct
fill. Only C-contiguous arrays of the dtypes below are accepted, checked when the table is built.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numba as nb
import numpy as np
from numba import types
from numba.extending import intrinsic

from core.errors import UsageError

if TYPE_CHECKING:
    from llvmlite import ir
    from numba.core.base import BaseContext

#: a table row: the address, then up to MAX_NDIM extents
ROW = 1 + 5
MAX_NDIM = ROW - 1
_DTYPES = {np.dtype(np.float64): types.float64, np.dtype(np.float32): types.float32,
           np.dtype(np.int64): types.int64, np.dtype(np.uint8): types.uint8}


class ArrayTable:
    """Keeps ``arrays`` alive and describes them in ``table`` (int64, len(arrays) * ROW).

    Hold the ArrayTable itself as long as ``table`` is used: the table holds addresses, not references, and an
    array only this object refers to is freed with it (compiled code would then read reused memory)."""

    def __init__(self, arrays: Sequence[np.ndarray], names: Sequence[str] | None = None) -> None:
        names = list(names) if names is not None else [f"#{k}" for k in range(len(arrays))]
        self.arrays = tuple(arrays)
        self.table = np.zeros(len(self.arrays) * ROW, dtype=np.int64)
        for k, (a, name) in enumerate(zip(self.arrays, names, strict=True)):
            if not isinstance(a, np.ndarray) or a.dtype not in _DTYPES or not a.flags.c_contiguous \
                    or not 1 <= a.ndim <= MAX_NDIM or not a.flags.writeable:
                raise UsageError(f"array table: {name} must be a writeable C-contiguous array of 1..{MAX_NDIM} "
                                 f"dimensions and dtype float64/float32/int64/uint8 (got "
                                 f"{getattr(a, 'dtype', type(a))} {getattr(a, 'shape', '')})")
            row = self.table[k * ROW:(k + 1) * ROW]
            row[0] = a.__array_interface__["data"][0]  # the address (a.ctypes.data builds a ctypes object)
            row[1:1 + a.ndim] = a.shape


#: an integer in compiled code: an int64 scalar read from an array or a Python int (numpy's stubs keep them apart)
Int64 = int | np.int64
#: a compiled view of array k of table t (``view(t, k)``)
Viewer = Callable[[np.ndarray, int], np.ndarray]


def _pointer_intrinsic(dtype: types.Type) -> Any:
    """``as_pointer(address)``: a numba intrinsic, callable in compiled code only (numba gives it no public type)."""
    @intrinsic
    def as_pointer(typingctx: object, address: types.Type) -> tuple:
        """The int64 ``address`` as a pointer to ``dtype`` (what ``numba.carray`` views)."""
        sig = types.CPointer(dtype)(types.int64)

        def codegen(context: BaseContext, builder: ir.IRBuilder, signature: object, args: tuple) -> ir.Value:
            return builder.inttoptr(args[0], context.get_value_type(types.CPointer(dtype)))

        return sig, codegen

    return as_pointer


f64_ptr = _pointer_intrinsic(types.float64)
f32_ptr = _pointer_intrinsic(types.float32)
i64_ptr = _pointer_intrinsic(types.int64)
u8_ptr = _pointer_intrinsic(types.uint8)


# a table row's extents as the shape tuple carray needs (its length fixed at compile time: one per ndim)
@nb.njit(inline="always")
def _shape_1(t: np.ndarray, b: int) -> tuple:
    return (t[b + 1],)


@nb.njit(inline="always")
def _shape_2(t: np.ndarray, b: int) -> tuple:
    return (t[b + 1], t[b + 2])


@nb.njit(inline="always")
def _shape_3(t: np.ndarray, b: int) -> tuple:
    return (t[b + 1], t[b + 2], t[b + 3])


@nb.njit(inline="always")
def _shape_4(t: np.ndarray, b: int) -> tuple:
    return (t[b + 1], t[b + 2], t[b + 3], t[b + 4])


@nb.njit(inline="always")
def _shape_5(t: np.ndarray, b: int) -> tuple:
    return (t[b + 1], t[b + 2], t[b + 3], t[b + 4], t[b + 5])


def _viewer(as_pointer: Any, shape: Callable[[np.ndarray, int], tuple]) -> Viewer:
    """A compiled ``view(t, k)``: array k of table t as an array of that dtype and ndim."""

    @nb.njit(inline="always")
    def view(t: np.ndarray, k: int) -> np.ndarray:
        b = k * ROW
        return nb.carray(as_pointer(t[b]), shape(t, b))

    return view


# the viewers the tick uses, by dtype and ndim
f64_1, f64_2, f64_3 = _viewer(f64_ptr, _shape_1), _viewer(f64_ptr, _shape_2), _viewer(f64_ptr, _shape_3)
f64_4, f64_5 = _viewer(f64_ptr, _shape_4), _viewer(f64_ptr, _shape_5)
f32_2, f32_4, f32_5 = _viewer(f32_ptr, _shape_2), _viewer(f32_ptr, _shape_4), _viewer(f32_ptr, _shape_5)
i64_1, i64_2, i64_3 = _viewer(i64_ptr, _shape_1), _viewer(i64_ptr, _shape_2), _viewer(i64_ptr, _shape_3)
u8_1, u8_2 = _viewer(u8_ptr, _shape_1), _viewer(u8_ptr, _shape_2)
