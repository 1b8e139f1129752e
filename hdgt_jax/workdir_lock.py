"""One run per workdir: an exclusive lock on ``WORKDIR/run.lock`` while a run trains.

The lock is an ``fcntl.flock`` on the file, so the kernel releases it when the holder exits
for any reason (a crash, SIGKILL): a lock left by a dead process is free to take, and the
new holder says whose it was. The file holds the holder's pid, host, start time and command,
which the error of a second run names.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import sys
import time
from typing import Any

LOCK_FILE = "run.lock"


class WorkdirInUseError(RuntimeError):
    """Another live process holds the workdir's lock."""


class WorkdirLock:
    """``with WorkdirLock(workdir):`` holds the workdir's lock for the block.

    Raises WorkdirInUseError (naming the holder's pid, host, start time and command) when
    another process holds it.
    """

    def __init__(self, workdir: str):
        self.path = os.path.join(workdir, LOCK_FILE)
        self._fd: int | None = None

    def __enter__(self) -> WorkdirLock:
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = _describe(_read(fd))
            os.close(fd)
            raise WorkdirInUseError(
                f"the workdir {os.path.dirname(self.path)!r} is in use by {holder}: one run per "
                "workdir. Wait for it to finish (or stop it), or use another --workdir"
            ) from None
        previous = _read(fd)
        if previous and previous.get("pid") not in (None, os.getpid()):
            print(f"took over the lock of a run that is no longer running: {_describe(previous)}")
        info = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "started": time.strftime("%Y-%m-%d %H:%M:%S"),
            "command": " ".join(sys.argv),
        }
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(info).encode(), 0)
        os.fsync(fd)
        self._fd = fd
        return self

    def __exit__(self, *exc) -> None:
        if self._fd is not None:
            os.ftruncate(self._fd, 0)  # an empty file: nobody holds it
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None


def _read(fd: int) -> dict[str, Any]:
    try:
        return json.loads(os.pread(fd, 65536, 0).decode() or "{}")
    except (ValueError, UnicodeDecodeError):
        return {}


def _describe(info: dict[str, Any]) -> str:
    if not info:
        return "another process (no holder information in the lock file)"
    return (
        f"pid {info.get('pid')} on host {info.get('host')!r} (since {info.get('started')}: "
        f"{info.get('command')!r})"
    )
