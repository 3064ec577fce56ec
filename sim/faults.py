"""Fault injection that lives outside the devices: a data root that fills up after a number of bytes."""

from __future__ import annotations

import errno
import os
import threading
from pathlib import Path
from typing import Any


class QuotaSink:
    """Wraps a file sink (anything with `write(path, data, durable)`) and fails with ENOSPC, like a full disk, once
    `limit_bytes` have been written through it."""

    def __init__(self, inner: Any, limit_bytes: int):
        self.inner = inner
        self.limit_bytes = int(limit_bytes)
        self.written = 0
        self._lock = threading.Lock()

    def write(self, path: Path, data: bytes, durable: bool) -> None:
        with self._lock:
            if self.written + len(data) > self.limit_bytes:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
            self.written += len(data)
        self.inner.write(path, data, durable)
