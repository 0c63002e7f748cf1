"""An exclusive lock on a directory (a run directory, an experiment's output): one writer at a time.

``fcntl.flock`` on ``<dir>/.lock``: the kernel releases it when the holder exits, SIGKILL included, so a killed
run can be resumed at once, while a second process that tries to write the same directory gets a ConfigError
naming the holder.
"""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

from velm.errors import ConfigError, RunDirectoryError

__all__ = ["DirectoryLock"]


class DirectoryLock:
    """``with DirectoryLock(path, what="run directory"):`` holds the lock for the block (or acquire/release)."""

    def __init__(self, path: str | Path, what: str = "directory"):
        self.path, self.what = Path(path), what
        self._file = None

    def acquire(self) -> "DirectoryLock":
        try:
            f = open(self.path / ".lock", "a+")
        except OSError as exc:
            raise RunDirectoryError(f"cannot lock the {self.what} {self.path}: {exc.strerror or exc} (is it a "
                                    "directory on a writable file system?)") from None
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            holder = f.read().strip() or "unknown"
            f.close()
            raise ConfigError(f"the {self.what} {self.path} is being written by another velm process (pid {holder}); "
                              "wait for it to finish or stop it, then try again") from None
        f.seek(0)
        f.truncate()
        f.write(str(os.getpid()))
        f.flush()
        self._file = f
        return self

    def release(self) -> None:
        if self._file is not None:
            fcntl.flock(self._file, fcntl.LOCK_UN)
            self._file.close()
            self._file = None

    def __enter__(self) -> "DirectoryLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
