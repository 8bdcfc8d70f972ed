"""Claiming a run directory: one writer at a time.

`claim_run_dir(path)` is a context manager that holds `<path>/.polarface-lock` for its duration.
The lock is an exclusive `flock` on that file (the kernel drops it when the owner dies, even by
SIGKILL) and the file records the owner: host, pid and start time. A second claimant — another
`reconstruct --resume`, a batch worker, a user — gets `RunDirBusy` naming the owner.

A lock file whose recorded owner is a dead process on this host is taken over. A lock file from a
live process on this host is respected even when its `flock` is free (filesystems where `flock`
does nothing). A lock file from another host whose `flock` is free is respected too (we cannot see
whether that process lives): the error says to delete the file once that owner is known to be gone.
A recorded pid that is alive but whose process started after the recorded start time (read from
`/proc/PID/stat` and the boot time) is another process that was given the same pid: the lock is stale
and taken over.

The lock path must be a regular file or absent: a symbolic link (which would aim the lock's write at
any file) or anything else there is refused with one line, and the file is opened with `O_NOFOLLOW`.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import socket
import stat
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from polarface.errors import InputError

LOCK_NAME = ".polarface-lock"


@dataclass(frozen=True)
class LockOwner:
    host: str
    pid: int
    started: float  # Unix time

    def describe(self) -> str:
        when = time.strftime("%Y-%m-%d %H:%M:%S %Z", time.localtime(self.started))
        return f"pid {self.pid} on host {self.host}, since {when}"


class RunDirBusy(InputError):
    """The run directory is claimed by another live writer."""

    def __init__(self, path: Path, owner: LockOwner | None, hint: str = "") -> None:
        self.owner = owner
        who = owner.describe() if owner else "another process"
        super().__init__(path, f"run directory is in use by {who}{hint}",
                         expected="no other polarface process writing this run directory")


def pid_alive(pid: int) -> bool:
    """Whether a process with this pid exists on this host (one we may not signal counts as alive)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


# a process whose start lies this much after the recorded start is not the owner (the boot time in /proc/stat is
# whole seconds and moves with clock adjustments; the owner's own start is always before what it recorded)
START_SLACK_S = 30.0


def process_start_time(pid: int) -> float | None:
    """Unix time at which process `pid` started (Linux /proc), or None where that cannot be read."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        ticks = int(fields[19])  # field 22, starttime, in clock ticks since boot (fields after "comm)" from 3)
        btime = next(int(line.split()[1]) for line in Path("/proc/stat").read_text().splitlines()
                     if line.startswith("btime "))
        return btime + ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, StopIteration):
        return None


def owner_alive(owner: LockOwner) -> bool:
    """Whether the recorded owner (on this host) still runs: its pid is alive and that process did not
    start after the owner recorded its start (else the pid was reused by an unrelated process)."""
    if not pid_alive(owner.pid):
        return False
    started = process_start_time(owner.pid)
    return started is None or started <= owner.started + START_SLACK_S


def _refuse_odd_lock(lock: Path) -> None:
    """InputError if `lock` exists and is not a regular file (a symlink would aim our write anywhere)."""
    try:
        st = os.lstat(lock)
    except FileNotFoundError:
        return
    if not stat.S_ISREG(st.st_mode):
        what = "a symbolic link" if stat.S_ISLNK(st.st_mode) else "not a regular file"
        raise InputError(lock, f"the run directory's lock is {what}; polarface does not write through it",
                         expected="a regular file or none (remove it if the run directory is yours)")


def _read_owner(fd: int) -> LockOwner | None:
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        raw = os.read(fd, 4096)
        d = json.loads(raw.decode("utf-8")) if raw.strip() else None
        return LockOwner(str(d["host"]), int(d["pid"]), float(d["started"])) if isinstance(d, dict) else None
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _open_locked(lock: Path) -> tuple[int, LockOwner | None]:
    """Open the lock file and take its flock; retries if the file was replaced meanwhile."""
    while True:
        _refuse_odd_lock(lock)
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK, 0o644)
        except OSError as e:
            if e.errno == errno.ELOOP:  # made a symlink meanwhile
                _refuse_odd_lock(lock)
            raise
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            os.close(fd)
            _refuse_odd_lock(lock)
            raise InputError(lock, "the run directory's lock is not a regular file", expected="a regular file or none")
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            owner = _read_owner(fd)
            os.close(fd)
            if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise RunDirBusy(lock.parent, owner) from None
            raise
        try:  # the file we locked must still be the one at `lock` (a releasing owner unlinks it)
            same = os.stat(lock).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            return fd, _read_owner(fd)
        os.close(fd)


@contextmanager
def claim_run_dir(path: str | Path):
    """Hold the run directory `path` (created if missing) for one writer; yields the `LockOwner`."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    lock = path / LOCK_NAME
    fd, previous = _open_locked(lock)
    me = LockOwner(socket.gethostname(), os.getpid(), time.time())
    try:
        if previous is not None and (previous.host, previous.pid) != (me.host, me.pid):
            if previous.host == me.host and owner_alive(previous):
                raise RunDirBusy(path, previous, f" (if that process is not polarface writing here, delete {lock})")
            if previous.host != me.host:
                raise RunDirBusy(path, previous, f" (if it is gone, delete {lock})")
        os.ftruncate(fd, 0)
        os.lseek(fd, 0, os.SEEK_SET)
        os.write(fd, (json.dumps({"host": me.host, "pid": me.pid, "started": me.started}) + "\n").encode())
    except BaseException:
        os.close(fd)
        raise
    try:
        yield me
    finally:
        try:
            lock.unlink(missing_ok=True)
        finally:
            os.close(fd)

