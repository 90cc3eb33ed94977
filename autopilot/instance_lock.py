# instance_lock.py - one process of each kind per vehicle instance: an flock held for life
"""An exclusive advisory lock (``fcntl.flock``) that a process holds for its whole life,
so that a second autopilot (or simulator) of the same vehicle refuses to start.

The kernel drops an flock when the last descriptor of its open file goes, so the lock
dies with its holder however it dies (SIGKILL included) and is never stale. The file
itself stays: unlinking a lock file races with a process that has just opened it. The
holder writes its PID into the file once it holds the lock, so that the process it
refuses can name it.

Where the locks live: the instance's state folder, ``$XDG_STATE_HOME/quadpilot/
instance_N`` (``~/.local/state/...`` when unset), one file per process kind
(``sitl.lock``, ``autopilot.lock``). The autopilot also holds its parameter file's
(``params.txt.lock`` beside it: two autopilots writing one file would erase each other's
PARAM_SETs), see ``autopilot/__main__.py``.

Standard library only, so that the simulator can take its lock from here without
importing the autopilot.
"""
from __future__ import annotations

import errno
import fcntl
import os
import time
from pathlib import Path

__all__ = ["InstanceLocked", "InstanceLock", "acquire", "instance_state_dir",
           "another_vehicle_hint", "udp_port_holders", "describe_pid"]


def instance_state_dir(instance: int) -> Path:
    """The per-user state folder of vehicle instance N, as a tool keeps one."""
    state = os.environ.get("XDG_STATE_HOME") or Path.home() / ".local" / "state"
    return Path(state) / "quadpilot" / f"instance_{instance}"


def another_vehicle_hint(instance: int) -> str:
    """How to run another vehicle beside instance `instance` (PX4 SITL's scheme)."""
    other = instance + 1 if instance < 99 else instance - 1
    return (f"stop it first, or run another vehicle beside it with --instance N on both "
            f"its simulator and its autopilot (e.g. --instance {other}: simulator port "
            f"{4560 + other}, script port {14540 + other}, system id {other + 1})")


class InstanceLocked(RuntimeError):
    """Another process of this kind holds the instance's lock."""

    def __init__(self, kind: str, instance: int, path: Path, pid: int | None):
        self.kind, self.instance, self.path, self.pid = kind, instance, path, pid
        holder = (f"PID {pid}{describe_pid(pid)}" if pid is not None
                  else "a process whose PID is not in the file yet")
        super().__init__(
            f"instance {instance} already has a running {kind}: {holder} holds {path}; "
            f"{another_vehicle_hint(instance)}")


class InstanceLock:
    """A held lock: the open file. ``release()`` (or process exit) lets it go."""

    def __init__(self, kind: str, instance: int, path: Path, fd: int):
        self.kind, self.instance, self.path = kind, instance, path
        self._fd: int | None = fd

    @property
    def held(self) -> bool:
        return self._fd is not None

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)      # closing the only descriptor drops the flock
            self._fd = None

    def __enter__(self) -> "InstanceLock":
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def acquire(kind: str, instance: int, path: Path | str | None = None) -> InstanceLock:
    """Take the lock of process `kind` ("autopilot", "sitl") on vehicle `instance`.

    `path` is the lock file (default: ``instance_state_dir(instance) / f"{kind}.lock"``);
    its folder is created. Raises InstanceLocked when another process holds it, naming
    that process; OSError when the file cannot be created or opened.
    """
    path = Path(path) if path is not None else instance_state_dir(instance) / f"{kind}.lock"
    path.parent.mkdir(parents=True, exist_ok=True)
    # Not inherited by children (O_CLOEXEC): a child must not keep the lock alive.
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as e:
        os.close(fd)
        if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN):
            raise InstanceLocked(kind, instance, path, _read_pid(path)) from None
        raise
    # Written over the old holder's PID, then cut: a reader never sees the dead PID
    # alone (a shorter one leaves a mix for a moment, which it retries).
    data = f"{os.getpid()}\n".encode()
    os.pwrite(fd, data, 0)
    os.ftruncate(fd, len(data))
    return InstanceLock(kind, instance, path, fd)


def _read_pid(path: Path, attempts: int = 50) -> int | None:
    """The holder's PID from the file. The holder writes it just after taking the lock,
    so a file that is empty or still names a process that is gone (the last holder) is
    read again for a moment (50 x 10 ms) before giving up."""
    for _ in range(attempts):
        try:
            text = path.read_text().strip()
        except OSError:
            text = ""
        if text.isdigit() and _running(int(text)):
            return int(text)
        time.sleep(0.01)
    return None


def _running(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True         # another user's
    return True


def describe_pid(pid: int) -> str:
    """' (its command line)' from /proc, or '' when it cannot be read."""
    try:
        raw = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return ""
    words = [w.decode(errors="replace") for w in raw.split(b"\0") if w]
    if not words:
        return ""
    words[0] = os.path.basename(words[0])
    return f" ({' '.join(words)[:200]})"


def udp_port_holders(port: int) -> list[int]:
    """PIDs (of this user's processes: /proc shows no other's descriptors) with an IPv4
    UDP socket bound to `port` on any address; best effort, [] when /proc says nothing."""
    inodes = set()
    try:
        lines = Path("/proc/net/udp").read_text().splitlines()[1:]
    except OSError:
        return []
    for line in lines:
        fields = line.split()
        if len(fields) > 9 and int(fields[1].rsplit(":", 1)[1], 16) == port:
            inodes.add(f"socket:[{fields[9]}]")
    pids = []
    if not inodes:
        return pids
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            if any(os.readlink(fd) in inodes for fd in (proc / "fd").iterdir()):
                pids.append(int(proc.name))
        except OSError:
            continue   # gone, or not ours
    return sorted(pids)
