"""Element-wise operations for the loop's components, written once, run two ways.

The control chain (processor, adaptation, admittance, safety, lifecycle, loop) is written
against a small namespace `xp`:

- `VECTOR`: numpy arrays of shape (B,), one row per trial (the batched simulation);
- `SCALAR`: plain Python floats, ints and bools for one row (the real-time loop), where a
  numpy call on a one-element array costs about 1 us and a Python operation 50 ns.

Both give the same numbers: the same IEEE-754 double arithmetic, NaN propagating through
`minimum`/`maximum` as in numpy. Code using it keeps to element-wise expressions, combines
masks with `&` and `|` (never `and`/`or`), and rebinds state (`self.v = ...`) instead of
writing into it; the few per-row rare paths use `rows`, `get` and `put`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Protocol, TypeAlias, TypeVar

import numpy as np
import numpy.typing as npt

Value: TypeAlias = npt.NDArray[Any] | float
"""A per-row real value: an array of shape (B,) (VECTOR) or a Python float (SCALAR; an int or
a bool is one too)."""
Mask: TypeAlias = npt.NDArray[Any] | bool
"""A per-row truth value: a bool array (B,) or a Python bool."""
Bits: TypeAlias = npt.NDArray[Any] | int
"""Per-row integer codes or flag bits: an integer array (B,) or a Python int."""
V = TypeVar("V", bound=Value)
"""Whatever kind goes in comes out (where, minimum, put, ...)."""


class Namespace(Protocol):
    """The operations the control chain is written against, VECTOR and SCALAR alike. (The
    two implementations are looser: numpy's functions, Python's operators.) `full` and `of`
    make state of any kind: the attribute they are assigned to declares which."""

    scalar: bool

    def full(self, batch: int, value: float, dtype: npt.DTypeLike = float) -> Any: ...
    def of(self, values: Sequence[Any] | npt.NDArray[Any], dtype: npt.DTypeLike = float) -> Any: ...
    def isfinite(self, x: Value, /) -> Mask: ...
    def abs(self, x: V, /) -> V: ...
    def minimum(self, a: V, b: V, /) -> V: ...
    def maximum(self, a: V, b: V, /) -> V: ...
    def where(self, cond: Value, a: V, b: V, /) -> V: ...
    def copysign(self, a: Value, b: Value, /) -> Value: ...
    def power(self, a: Value, b: Value, /) -> Value: ...
    def invert(self, mask: Value, /) -> Mask: ...
    def any(self, mask: Value) -> bool: ...
    def all(self, mask: Value) -> bool: ...
    def rows(self, mask: Value) -> list[int]: ...
    def get(self, values: V, row: int) -> Any: ...
    def put(self, values: V, row: int, value: Any) -> V: ...
    def lookup(self, table: Any, index: Value, rows: Any) -> Value: ...


class Vector:
    """numpy arrays of shape (B,)."""

    scalar = False

    @staticmethod
    def full(batch: int, value: float, dtype: Any = float) -> Any:
        return np.full(batch, value, dtype=dtype)

    @staticmethod
    def of(values: Sequence[Any] | npt.NDArray[Any], dtype: Any = float) -> Any:
        """The per-row values (a row's value alone, in SCALAR)."""
        return np.array(values, dtype=dtype)

    isfinite: Any = staticmethod(np.isfinite)
    abs: Any = staticmethod(np.abs)
    minimum: Any = staticmethod(np.minimum)
    maximum: Any = staticmethod(np.maximum)
    where: Any = staticmethod(np.where)
    copysign: Any = staticmethod(np.copysign)
    power: Any = staticmethod(np.power)
    invert: Any = staticmethod(np.logical_not)

    @staticmethod
    def any(mask: Any) -> bool:
        return bool(mask.any())

    @staticmethod
    def all(mask: Any) -> bool:
        return bool(mask.all())

    @staticmethod
    def rows(mask: Any) -> list[int]:
        return [int(r) for r in np.flatnonzero(mask)]

    @staticmethod
    def get(values: Any, row: int) -> Any:
        return values[row].item()

    @staticmethod
    def put(values: Any, row: int, value: Any) -> Any:
        values[row] = value
        return values

    @staticmethod
    def lookup(table: Any, index: Any, rows: Any) -> Any:
        """table (B, K) at each row's index (B,)."""
        return table[rows, index]


class ScalarOps:
    """Python scalars for one row."""

    scalar = True

    @staticmethod
    def full(batch: int, value: float, dtype: Any = float) -> Any:
        if batch != 1:
            raise ValueError("scalar mode runs exactly one row")
        return _SCALAR_TYPES.get(np.dtype(dtype).kind, float)(value)

    @staticmethod
    def of(values: Sequence[Any] | npt.NDArray[Any], dtype: Any = float) -> Any:
        if len(values) != 1:
            raise ValueError("scalar mode runs exactly one row")
        return _SCALAR_TYPES.get(np.dtype(dtype).kind, float)(values[0])

    isfinite: Any = staticmethod(math.isfinite)
    abs: Any = staticmethod(abs)
    copysign: Any = staticmethod(math.copysign)

    @staticmethod
    def invert(mask: Any) -> bool:
        return not mask

    @staticmethod
    def minimum(a: Any, b: Any) -> Any:
        return a if (a <= b or a != a) else b  # NaN propagates, as np.minimum

    @staticmethod
    def maximum(a: Any, b: Any) -> Any:
        return a if (a >= b or a != a) else b

    @staticmethod
    def where(cond: Any, a: Any, b: Any) -> Any:
        return a if cond else b

    @staticmethod
    def power(a: Any, b: Any) -> Any:
        return float(np.power(a, b))  # numpy's pow, bit for bit the vector result

    @staticmethod
    def any(mask: Any) -> bool:
        return bool(mask)

    @staticmethod
    def all(mask: Any) -> bool:
        return bool(mask)

    @staticmethod
    def rows(mask: Any) -> list[int]:
        return [0] if mask else []

    @staticmethod
    def get(values: Any, row: int) -> Any:
        return values

    @staticmethod
    def put(values: Any, row: int, value: Any) -> Any:
        return value

    @staticmethod
    def lookup(table: Any, index: Any, rows: Any) -> Any:
        """table (K,) at the row's index."""
        return table[index]


_SCALAR_TYPES = {"f": float, "i": int, "u": int, "b": bool}

VECTOR: Namespace = Vector()
SCALAR: Namespace = ScalarOps()


def namespace(batch: int, scalar: bool) -> Namespace:
    """SCALAR for one row when asked, else VECTOR."""
    if scalar and batch != 1:
        raise ValueError("scalar mode runs exactly one row")
    return SCALAR if scalar else VECTOR
