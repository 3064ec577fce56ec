"""Writing a file so that a reader (or a crash) sees either the old file or the whole new one."""

from __future__ import annotations

import os
import secrets
from pathlib import Path


def write_atomic(path: Path, data: bytes, *, durable: bool = True, mode: int = 0o644) -> None:
    """Write `data` to a temporary file beside `path` (`.<name>.<random>.tmp`, created with `mode`), fsync it when
    `durable`, and rename it over `path` (atomic on POSIX). The temporary file is removed on any failure; the error
    (OSError) is the caller's to translate."""
    path = Path(path)
    temporary = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    descriptor = os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    try:
        with os.fdopen(descriptor, "wb") as handle:
            handle.write(data)
            if durable:
                handle.flush()
                os.fsync(handle.fileno())
        os.replace(temporary, path)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise
