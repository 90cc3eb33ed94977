# spawn.py - start child processes and always stop them again
"""Child processes (the simulator, the autopilot) that never outlive the script.

`Children` starts each child in its own session with stdout and stderr going to a
log file, and stops them all (SIGINT, then SIGTERM, then SIGKILL, to the child's own
process group) when the ``with`` block ends for any reason: success, an exception,
Ctrl-C (KeyboardInterrupt), SIGTERM/SIGHUP (after `raise_on_termination()`), and as a
last resort at interpreter exit (atexit). On Linux each child also gets
PR_SET_PDEATHSIG = SIGTERM, so even a parent killed with SIGKILL takes them along.

SIGINT comes first because the children are Python programs: KeyboardInterrupt
unwinds their ``finally`` blocks and closes their files (the simulator's truth.csv),
which Python's default SIGTERM action would not do.

A child that exits while it should be running is an error the parent must report:
`Children.check()` raises `ChildExited` ("autopilot exited with code 1, see
runs/x/autopilot.log").
"""
from __future__ import annotations

import atexit
import ctypes
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

__all__ = ["Children", "ChildExited", "raise_on_termination", "udp_port_free"]

_PR_SET_PDEATHSIG = 1


class ChildExited(RuntimeError):
    """A child process ended while the parent still needed it."""

    def __init__(self, name: str, code: int, log_path: Path):
        self.name, self.code, self.log_path = name, code, Path(log_path)
        how = f"was killed by signal {-code}" if code < 0 else f"exited with code {code}"
        super().__init__(f"{name} {how}, see {log_path}")


@dataclass
class _Child:
    name: str
    process: subprocess.Popen
    log_path: Path
    log_file: object


def _die_with_parent() -> None:  # runs in the child between fork and exec
    try:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    except Exception:  # noqa: BLE001 - not Linux: the other mechanisms still apply
        pass


def udp_port_free(port: int, host: str = "127.0.0.1") -> bool:
    """True if nothing is bound to UDP `host`:`port` (a trial bind, no SO_REUSEADDR).

    Checked before spawning, so that a second flight on the same machine fails with a
    clear message instead of talking to the first flight's autopilot.
    """
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind((host, int(port)))
        except (OSError, OverflowError):
            return False
    return True


def raise_on_termination() -> None:
    """Turn SIGTERM and SIGHUP into SystemExit(128 + signal) so ``finally`` blocks run.

    (SIGINT already raises KeyboardInterrupt.) Call from the main thread.
    """
    def handler(signum, _frame):
        raise SystemExit(128 + signum)
    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, handler)


class Children:
    """A set of child processes that are stopped together, whatever happens.

    Parameters
    ----------
    stop_timeout_s : float
        How long each stage of the stop (SIGINT, SIGTERM) waits for the children [s].
    """

    def __init__(self, stop_timeout_s: float = 3.0):
        self.stop_timeout_s = float(stop_timeout_s)
        self._children: list[_Child] = []
        self._stopping = False
        self._atexit_registered = False

    # -- starting and watching -------------------------------------------------------
    def start(self, name: str, argv: Sequence[str], log_path: Path,
              env: dict[str, str] | None = None) -> subprocess.Popen:
        """Start `argv` as child `name`, its stdout and stderr written to `log_path`."""
        if not self._atexit_registered:
            atexit.register(self.stop)
            self._atexit_registered = True
        log_path = Path(log_path)
        log_path.parent.mkdir(parents=True, exist_ok=True)
        log_file = open(log_path, "wb")
        child_env = dict(os.environ if env is None else env)
        child_env.setdefault("PYTHONUNBUFFERED", "1")
        try:
            process = subprocess.Popen(
                list(argv), stdin=subprocess.DEVNULL, stdout=log_file, stderr=subprocess.STDOUT,
                env=child_env, start_new_session=True,
                preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None)
        except OSError as e:
            log_file.close()
            raise RuntimeError(f"could not start {name} ({argv[0]}): {e}") from None
        self._children.append(_Child(name, process, log_path, log_file))
        return process

    @property
    def pids(self) -> dict[str, int]:
        """{name: pid} of every child started (running or not)."""
        return {c.name: c.process.pid for c in self._children}

    def check(self) -> None:
        """Raise `ChildExited` for the first child that is no longer running."""
        if self._stopping:
            return
        for c in self._children:
            code = c.process.poll()
            if code is not None:
                raise ChildExited(c.name, code, c.log_path)

    # -- stopping --------------------------------------------------------------------
    def stop(self) -> dict[str, int]:
        """Stop every child (idempotent) and return {name: exit code}.

        SIGINT, wait; SIGTERM, wait; SIGKILL, wait; each to the child's process group.
        A second Ctrl-C while stopping is ignored so that the stop always completes.
        """
        self._stopping = True
        previous = _ignore_sigint()
        try:
            running = [c for c in self._children if c.process.poll() is None]
            for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
                if not running:
                    break
                for c in running:
                    _signal_group(c.process, sig)
                deadline = time.monotonic() + (self.stop_timeout_s if sig != signal.SIGKILL
                                               else 10.0)
                for c in running:
                    try:
                        c.process.wait(timeout=max(0.0, deadline - time.monotonic()))
                    except subprocess.TimeoutExpired:
                        pass
                running = [c for c in running if c.process.poll() is None]
            for c in self._children:
                if not c.log_file.closed:
                    c.log_file.close()
        finally:
            _restore_sigint(previous)
        return {c.name: c.process.returncode for c in self._children}

    def __enter__(self) -> "Children":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def _signal_group(process: subprocess.Popen, sig: int) -> None:
    # start_new_session made the child the leader of its own group: pgid == pid. Only
    # called for a child not yet reaped, so the id cannot belong to anyone else.
    try:
        os.killpg(process.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def _ignore_sigint():
    try:
        return signal.signal(signal.SIGINT, signal.SIG_IGN)
    except ValueError:  # not the main thread
        return None


def _restore_sigint(previous) -> None:
    if previous is not None:
        signal.signal(signal.SIGINT, previous)
