"""Who may drive the rig, and who may tell the daemon what to do.

- `RigLock`: an exclusive `fcntl.flock` on `<data>/daemon/rig.lock`, held by the process that drives the hardware
  (the daemon for its whole life, an in-process `rig capture` for one capture). The kernel releases it when the
  process ends, however it ends (kill -9 included), so a stale lock never blocks a restart.
- `ensure_token`: the bearer token of the daemon's mutating endpoints, created at first start in
  `<data>/daemon/token` with mode 0600.
- `token_proof`: the daemon's answer to a client's challenge, proving it holds the token without sending it.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import hmac
import json
import os
import secrets
import stat
from pathlib import Path
from typing import Any

from rig.atomic import write_atomic
from rig.errors import ConfigError, RigBusy, StorageError

DAEMON_DIR = "daemon"


def daemon_dir(data_root: str | Path) -> Path:
    """`<data>/daemon/`, created (mode 0700) when missing."""
    directory = Path(data_root).absolute() / DAEMON_DIR
    try:
        directory.mkdir(parents=True, exist_ok=True, mode=0o700)
    except OSError as exc:
        raise StorageError(f"cannot create {directory}: {exc.strerror}; choose a writable --data directory") from None
    return directory


class RigLock:
    """The exclusive lock on one data root's rig. `acquire()` raises RigBusy naming the holder; `release()` (or the
    end of the process) frees it. Usable as a context manager."""

    def __init__(self, data_root: str | Path, holder: str = "rig capture"):
        self.path = daemon_dir(data_root) / "rig.lock"
        self.holder = holder
        self._fd: int | None = None

    def acquire(self) -> RigLock:
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o600)
        except OSError as exc:
            raise StorageError(
                f"cannot open the rig lock {self.path}: {exc.strerror}; choose a writable --data"
            ) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            other = read_lock_holder(self.path)
            who = f"{other.get('holder', 'another process')} (pid {other.get('pid', '?')})" if other else "a process"
            hint = (
                " Submit the capture to the daemon instead (rig capture finds it through RIG_DAEMON or "
                f"{self.path.parent / 'daemon.json'}), or stop it first."
                if other.get("holder") == "rig daemon"
                else " Wait for it to finish."
            )
            raise RigBusy(f"the rig of data root {self.path.parent.parent} is in use by {who}.{hint}") from None
        os.ftruncate(fd, 0)
        os.write(fd, json.dumps({"pid": os.getpid(), "holder": self.holder}).encode())
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            with contextlib.suppress(OSError):
                os.ftruncate(self._fd, 0)
            os.close(self._fd)  # closing the descriptor drops the flock
            self._fd = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def __enter__(self) -> RigLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


def read_lock_holder(path: Path) -> dict[str, Any]:
    """What the lock file says about its holder ({} when empty or unreadable)."""
    try:
        value = json.loads(path.read_text() or "{}")
    except (OSError, ValueError):
        return {}
    return value if isinstance(value, dict) else {}


def ensure_token(data_root: str | Path) -> tuple[str, Path, bool]:
    """(token, its file, created now?). The file `<data>/daemon/token` is created with mode 0600 (O_EXCL, so two
    starts never race to two tokens); an existing token file that other users can read is refused."""
    path = daemon_dir(data_root) / "token"
    token = secrets.token_urlsafe(32)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        return _read_token(path), path, False
    with os.fdopen(fd, "w") as handle:
        handle.write(token + "\n")
        handle.flush()
        os.fsync(handle.fileno())
    return token, path, True


def _read_token(path: Path) -> str:
    mode = stat.S_IMODE(path.stat().st_mode)
    if mode & 0o077:
        raise ConfigError(
            f"the daemon token {path} is readable by other users (mode {mode:04o}); run chmod 600 {path}, or delete "
            "it to have a new token made at the next start"
        )
    token = path.read_text().strip()
    if len(token) < 16:
        raise ConfigError(f"the daemon token {path} is empty or too short; delete it to have a new one made")
    return token


def write_json_atomic(path: Path, content: Any) -> None:
    """Write JSON to a temp file beside `path`, fsync, rename over it (mode 0600)."""
    write_atomic(path, json.dumps(content, indent=1).encode(), mode=0o600)


PROOF_CONTEXT = b"rig-daemon/1 server proof"


def token_proof(token: str, client_nonce: str, server_nonce: str, address: tuple[str, int]) -> str:
    """HMAC-SHA256(token, context | client nonce | server nonce | the daemon's socket address), hex: what the daemon
    answers to a client's challenge (GET /api/hello?nonce=...) to prove it holds the token before the client sends
    it. The address (IP and port of the daemon's end of this very connection) binds the proof to the connection, so a
    program squatting another port cannot relay the challenge to the real daemon and pass its answer on."""
    message = b"\n".join(
        (PROOF_CONTEXT, client_nonce.encode(), server_nonce.encode(), f"{address[0]} {int(address[1])}".encode())
    )
    return hmac.new(token.encode(), message, hashlib.sha256).hexdigest()
