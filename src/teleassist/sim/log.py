"""Run logs: named arrays plus a JSON header, saved as one ``.npz`` file.

Every array's first axis is time (N ticks, ``t`` (N,) [s]). The header is a JSON-able dict (robot,
objects' specs, control_dt, seed, versions, ...) stored in the ``.npz`` as a JSON string under the key
``__header__``; loading never unpickles anything (``allow_pickle=False``).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Iterator, Mapping

import numpy as np

from ..errors import InputError
from ..files import load_npz, save_npz

__all__ = ["Log", "HEADER_KEY"]

HEADER_KEY = "__header__"


class Log:
    """Named time-series arrays with a JSON header. ``log["q"]``, ``"q" in log``, ``log.keys()``,
    ``len(log)`` (number of ticks), ``log.header``."""

    def __init__(self, arrays: Mapping[str, np.ndarray], header: Mapping | None = None) -> None:
        if "t" not in arrays:
            raise InputError("arrays: a log needs a time array 't' (N,) [s]")
        t = np.asarray(arrays["t"])
        if t.ndim != 1:
            raise InputError(f"arrays['t']: expected shape (N,), got {t.shape}")
        n = t.shape[0]
        self.arrays: dict[str, np.ndarray] = {}
        for key, val in arrays.items():
            if not isinstance(key, str) or key == HEADER_KEY:
                raise InputError(f"arrays: invalid key {key!r}")
            arr = np.asarray(val)
            if arr.dtype == object:
                raise InputError(f"arrays[{key!r}]: object arrays cannot be logged (got dtype object)")
            if arr.ndim == 0 or arr.shape[0] != n:
                raise InputError(f"arrays[{key!r}]: expected a first axis of length N = {n} (like 't'), got shape {arr.shape}")
            self.arrays[key] = arr
        header = dict(header or {})
        try:
            json.dumps(header)
        except (TypeError, ValueError) as err:
            raise InputError(f"header: must be JSON-able ({err})") from None
        self.header = header

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray] | None = None, header: Mapping | None = None, **named: np.ndarray) -> "Log":
        """``Log.from_arrays({"t": ..., "q": ...}, header)`` or ``Log.from_arrays(t=..., q=..., header=...)``."""
        merged = dict(arrays or {})
        merged.update(named)
        return cls(merged, header)

    def __getitem__(self, key: str) -> np.ndarray:
        try:
            return self.arrays[key]
        except KeyError:
            raise KeyError(f"log has no array {key!r}; it has {sorted(self.arrays)}") from None

    def __contains__(self, key: object) -> bool:
        return key in self.arrays

    def keys(self) -> Iterator[str]:
        return iter(self.arrays)

    def __len__(self) -> int:
        return int(self.arrays["t"].shape[0])

    def save(self, path: str | os.PathLike) -> Path:
        """Write ``path`` (``.npz`` appended if missing) atomically (temporary file + rename: a kill
        or a full disk leaves the previous file or none, never a truncated one); returns the path."""
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_name(path.name + ".npz")
        payload = dict(self.arrays)
        payload[HEADER_KEY] = np.array(json.dumps(self.header, sort_keys=True))
        return save_npz(path, payload)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Log":
        """Read a log written by :meth:`save`."""
        path = Path(path)
        arrays = load_npz(path, "log file (.npz)")
        if HEADER_KEY not in arrays:
            raise InputError(f"{path}: {HEADER_KEY}: missing (not a teleassist log)")
        try:
            header = json.loads(str(arrays.pop(HEADER_KEY)))
        except ValueError as err:
            raise InputError(f"{path}: {HEADER_KEY}: not valid JSON ({err})") from None
        if not isinstance(header, dict):
            raise InputError(f"{path}: {HEADER_KEY}: expected a JSON object")
        try:
            log = cls(arrays, header)
        except InputError as err:
            raise InputError(f"{path}: {err}") from None
        t = log.arrays["t"]
        if t.dtype.kind not in "fiu" or not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
            raise InputError(f"{path}: t: time must be finite and strictly increasing (a damaged or edited log)")
        return log

    def equal(self, other: "Log", ignore_header: tuple[str, ...] = ("wall_time",)) -> bool:
        """Bit-for-bit equality of the arrays (NaNs equal) and of the header outside ``ignore_header``."""
        if set(self.arrays) != set(other.arrays):
            return False
        for k, a in self.arrays.items():
            b = other.arrays[k]
            if a.shape != b.shape or a.dtype != b.dtype or a.tobytes() != b.tobytes():
                return False
        h1 = {k: v for k, v in self.header.items() if k not in ignore_header}
        h2 = {k: v for k, v in other.header.items() if k not in ignore_header}
        return h1 == h2

    def __repr__(self) -> str:
        return f"Log({len(self)} ticks, arrays={sorted(self.arrays)})"
