"""Exclusive ownership: one process per run directory and per instrument resource.

A lock is a file held with ``flock(2)`` on an open descriptor. The kernel
releases it when the owning process ends, however it ends (SIGKILL too), so
the lock of a dead process is taken over by the next owner with no cleanup.
While held, the file records the holder as one JSON line (pid, host, since)
for the refusal message; on release it is emptied, never deleted (deleting
would let two processes hold locks on two inodes of one name).

On a filesystem without ``flock`` (some network mounts) the record alone
decides: a holder on this host whose pid is gone is stale and taken over; a
live one, or one on another host, refuses.

Run directories lock ``state/lock``. Instruments lock a file per VISA
resource string in :func:`lock_dir` (``$LABRL_LOCK_DIR``, else
``/tmp/labrl-locks``: one folder for every user of the machine, because an
instrument is shared by all of them), named by a hash of the string.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import os
import socket
import stat
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from types import TracebackType

from labrl.errors import LockedError, StorageError

LOCK_DIR_ENV = "LABRL_LOCK_DIR"
DEFAULT_LOCK_DIR = Path("/tmp/labrl-locks")
#: errnos of a filesystem that does not support flock(2)
_NO_FLOCK = {errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL}


@dataclass(frozen=True)
class Holder:
    """Who holds a lock: process id, host name, UTC time it was taken (ISO 8601)."""

    pid: int
    host: str
    since: str

    def __str__(self) -> str:
        return f"pid {self.pid} on {self.host} since {self.since}"

    @classmethod
    def me(cls) -> Holder:
        since = datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
        return cls(os.getpid(), socket.gethostname(), since)

    def is_alive(self) -> bool:
        """False only for a holder on this host whose process is gone."""
        if self.host != socket.gethostname():
            return True  # cannot tell: assume it runs
        try:
            os.kill(self.pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:  # another user's live process
            return True
        return True


def _parse(text: str) -> Holder | None:
    try:
        data = json.loads(text)
        return Holder(int(data["pid"]), str(data["host"]), str(data["since"]))
    except (ValueError, KeyError, TypeError):
        return None


class Lock:
    """An exclusive lock on ``path``; ``what`` names the locked thing in messages.

    ``shared``: the file is made writable by every user (an instrument's lock,
    taken over by whoever uses it next). Use as a context manager, or
    :meth:`acquire` / :meth:`release`. Not
    re-entrant: a second Lock on the same path, in any process, is refused.
    """

    def __init__(self, path: Path, what: str, shared: bool = False):
        self.path = Path(path)
        self.what = what
        self.shared = shared  # writable by every user (instrument locks), not just the umask's
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def holder(self) -> Holder | None:
        """The recorded holder, or None if the file is empty, missing or not a record.

        A holder writes its record just after taking the lock, so an empty
        file is read again for up to 0.5 s before None is returned.
        """
        deadline = time.monotonic() + 0.5
        while True:
            try:
                text = self.path.read_text()
            except OSError:
                return None
            if text.strip() or time.monotonic() > deadline:
                return _parse(text)
            time.sleep(0.02)

    def acquire(self) -> None:
        """Take the lock or refuse at once.

        Raises:
            LockedError: another process holds it (the message names it).
            StorageError: the lock file cannot be created or written.
        """
        if self._fd is not None:
            raise RuntimeError(f"{self.path}: already held by this Lock")
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC | os.O_NOFOLLOW, 0o666)
        except OSError as exc:
            raise StorageError(f"cannot open the lock {self.path}: {exc.strerror}") from None
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise self._refusal(self.holder()) from None
            except OSError as exc:
                if exc.errno not in _NO_FLOCK:
                    raise
                old = self.holder()  # no flock here: the record decides
                if old is not None and old.is_alive() and old.pid != os.getpid():
                    raise self._refusal(old) from None
            if self.shared:
                with contextlib.suppress(OSError):  # other users may take it over later
                    if os.fstat(fd).st_uid == os.geteuid():
                        os.fchmod(fd, 0o666)
            record = json.dumps(vars(Holder.me())).encode() + b"\n"
            os.ftruncate(fd, 0)
            os.pwrite(fd, record, 0)
        except LockedError:
            os.close(fd)
            raise
        except OSError as exc:
            os.close(fd)
            if exc.errno in (errno.ENOSPC, errno.EDQUOT):
                raise StorageError(f"no space left on device writing {self.path}") from None
            raise StorageError(f"cannot take the lock {self.path}: {exc.strerror}") from None
        self._fd = fd

    def release(self) -> None:
        """Empty the record and let go (safe to call when not held)."""
        fd, self._fd = self._fd, None
        if fd is None:
            return
        try:
            with contextlib.suppress(OSError):
                os.ftruncate(fd, 0)
        finally:
            os.close(fd)  # closing the last descriptor releases the flock

    def _refusal(self, holder: Holder | None) -> LockedError:
        who = str(holder) if holder is not None else "another process (no record)"
        return LockedError(f"{self.what} is in use by {who}; lock file {self.path}")

    def __enter__(self) -> Lock:
        self.acquire()
        return self

    def __exit__(
        self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.release()


def run_lock(run_path: Path) -> Lock:
    """The lock of the run directory at ``run_path`` (``state/lock``)."""
    return Lock(Path(run_path) / "state" / "lock", f"run directory {run_path}")


def lock_dir() -> Path:
    """The folder of instrument locks, created world-writable and sticky like /tmp.

    Raises:
        StorageError: it cannot be created, or it is a symbolic link.
    """
    path = Path(os.environ.get(LOCK_DIR_ENV) or DEFAULT_LOCK_DIR)
    try:
        path.mkdir(parents=True, exist_ok=True)
        info = path.lstat()
        if not stat.S_ISDIR(info.st_mode):
            raise StorageError(f"the lock folder {path} is not a directory")
        if info.st_uid == os.geteuid() and stat.S_IMODE(info.st_mode) != 0o1777:
            path.chmod(0o1777)
    except OSError as exc:
        raise StorageError(f"cannot use the lock folder {path}: {exc.strerror}") from None
    return path


def resource_key(resource: str) -> str:
    """A VISA resource string as locked: case and surrounding blanks do not matter."""
    return resource.strip().upper()


def resource_lock(resource: str) -> Lock:
    """The lock of one instrument, by its VISA resource string."""
    digest = hashlib.sha256(resource_key(resource).encode()).hexdigest()[:24]
    return Lock(lock_dir() / f"{digest}.lock", f"instrument {resource.strip()}", shared=True)
