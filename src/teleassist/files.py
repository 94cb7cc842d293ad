"""Files that are never left half-written and never crash their reader.

:func:`save_npz` writes a temporary file next to the target, flushes it to disk and renames it over
the target (``os.replace``, atomic on POSIX): a kill, a full disk or an exception during the write
leaves the previous file (or none), never a truncated one. :func:`load_npz` reads every array of an
``.npz`` without unpickling, turning any damage (empty, truncated, not a zip, a corrupt member) into
one :class:`~teleassist.errors.InputError` naming the file.
"""

from __future__ import annotations

import os
import tempfile
import zipfile
import zlib
from pathlib import Path
from typing import Mapping

import numpy as np

from .errors import InputError

__all__ = ["save_npz", "load_npz", "check_writable"]


def save_npz(path: str | os.PathLike, arrays: Mapping[str, np.ndarray], compressed: bool = True) -> Path:
    """Write ``arrays`` to ``path`` (an ``.npz``) atomically; returns ``path``."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            (np.savez_compressed if compressed else np.savez)(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    return path


def load_npz(path: str | os.PathLike, what: str = ".npz file") -> dict[str, np.ndarray]:
    """Every array of the ``.npz`` at ``path``; InputError ``<path>: not a readable <what> (...)``."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such {what}")
    try:
        npz = np.load(path, allow_pickle=False)
        if not isinstance(npz, np.lib.npyio.NpzFile):
            raise ValueError("a single array, not an .npz archive")
        with npz:
            return {k: npz[k] for k in npz.files}
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error) as err:
        raise InputError(f"{path}: not a readable {what} ({type(err).__name__}: {err or 'empty'})") from None


def check_writable(directory: str | os.PathLike) -> Path:
    """Create ``directory`` if needed and prove a file can be written there (before a long run);
    InputError naming it otherwise."""
    d = Path(directory)
    try:
        d.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=d, prefix=".teleassist-probe-"):
            pass
    except OSError as err:
        raise InputError(f"{d}: cannot write there ({err.strerror or err})") from None
    return d


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask
