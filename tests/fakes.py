"""Stand-ins for things a test cannot make for real (a full disk)."""

from __future__ import annotations

import errno
import io
from pathlib import Path


class FullDisk(io.RawIOBase):
    """A file on a disk with ``budget`` bytes free: a short write, then ENOSPC."""

    def __init__(self, path: Path, budget: int) -> None:
        self._f = open(path, "xb", buffering=0)
        self._left = budget

    def writable(self) -> bool:
        return True

    def write(self, b) -> int:  # type: ignore[no-untyped-def]
        if self._left <= 0:
            raise OSError(errno.ENOSPC, "No space left on device")
        data = bytes(b)[: self._left]
        self._left -= len(data)
        return self._f.write(data) or 0

    def seekable(self) -> bool:
        return True

    def seek(self, offset: int, whence: int = 0) -> int:
        return self._f.seek(offset, whence)

    def fileno(self) -> int:
        return self._f.fileno()

    def close(self) -> None:
        self._f.close()
        super().close()
