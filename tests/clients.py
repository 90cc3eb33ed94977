# clients.py - the real ground-station clients (MAVProxy, MAVSDK) against a test Stack
"""Run MAVProxy and MAVSDK-Python against ``stack.Stack`` on loopback only.

Both clients listen (``udpin``) on a free 127.0.0.1 port P; the autopilot gets one more
ground-station link ``--gcs udpout:127.0.0.1:P`` (``Stack(extra_gcs_urls=...)``), as PX4
SITL sends to 14550/14540 first. The Stack's own pymavlink ``GcsClient`` stays
connected on its port: it watches the vehicle (HEARTBEAT, EXTENDED_SYS_STATE, STATUSTEXT,
mission download) while the client under test acts. The autopilot answers a request only
on the link it came from, so the watcher never sees the client's COMMAND_ACKs or mission
traffic; it sees everything the vehicle broadcasts.

Every child is started with ``gcs_scripts.spawn.Children`` (the Stack's own set: own
process group, PR_SET_PDEATHSIG, SIGINT -> SIGTERM -> SIGKILL when the Stack stops), so
neither MAVProxy nor mavsdk_server outlives a test.

MAVProxy (``MavProxy``)::

    mavproxy.py --master udpin:127.0.0.1:P --state-basedir DIR --default-modules
                wp,param,arm,mode,cmdlong

with cwd = DIR, HOME = DIR (no ~/.mavinit.scr, ~/.mavproxy of the developer's), no
DISPLAY and ``MPLBACKEND=Agg``. Its mav.tlog, mav.tlog.raw and mav.parm go to DIR. It
runs as an interactive MAVProxy whose stdin is a FIFO in DIR (``Children`` gives its
children /dev/null as stdin, so a ``sh -c 'exec "$@" < FIFO'`` wrapper opens it): each
``send("cmd")`` is one command line, processed after the vehicle is known (``--cmd``
runs its commands before the first HEARTBEAT, when MAVProxy has no target yet and its
udpin socket no peer address, so anything sent then is lost; and ``--non-interactive``
/ ``--daemon`` read no stdin at all). Its stdout (with stderr) goes to DIR/mavproxy.log;
``expect(regex)`` waits for a line there.

MAVSDK (``MavsdkClient``): the ``mavsdk_server`` binary shipped in the ``mavsdk-grpc``
wheel, started as a child::

    mavsdk_server -p 0 --sysid 245 --compid 190 udpin://127.0.0.1:P

(``-p 0``: it picks its own gRPC port and logs it, "Server set to listen on
0.0.0.0:G"; the gRPC server binds ALL interfaces, there is no option to bind only
loopback), then ``System(mavsdk_server_address="127.0.0.1", port=G)`` and
``await system.connect()`` (``attach()``): the Python side connects to the running
server and does not spawn its own (``System(mavsdk_server_address=None)`` would, with
``System.__del__`` as its only cleanup). mavsdk_server opens its gRPC port only once it
has discovered a system, so the port in its log also says "vehicle seen". Everything is
awaited with a timeout (``within``), each test body bounded as a whole (``run_async``),
all in one event loop per process (grpc.aio needs that).
"""
from __future__ import annotations

import asyncio
import math
import os
import re
import selectors
import socket
import sys
import threading
import time
from pathlib import Path
from typing import Awaitable, Callable, Sequence, TypeVar


from stack import Stack, free_udp_port, wait_until

# gRPC (MAVSDK's) logs an INFO line at every fork while its threads run ("skipping
# fork() handlers"): each child process started by a test. Errors only.
os.environ.setdefault("GRPC_VERBOSITY", "ERROR")

__all__ = ["MAVPROXY", "MAVPROXY_MODULES", "Tap", "MavProxy",
           "MavsdkClient", "mavsdk_server_path", "within", "run_async", "first", "pump",
           "watched", "read_wpl_items"]

#: The mavproxy.py script of this interpreter's environment (the venv's bin/).
MAVPROXY = Path(sys.executable).with_name("mavproxy.py")
#: MAVProxy modules loaded (the `link` module always is). Left out of MAVProxy's
#: default list: signing (reads ~/.mavproxy keys), log, rally, fence (says "fence
#: breach" on every SYS_STATUS without the GEOFENCE bit), ftp (mission/param transfer
#: over MAVLink FTP), relay, tuneopt, calibration, rc, auxopt, misc, battery, terrain
#: (would fetch SRTM tiles from the network), output, adsb, layout.
MAVPROXY_MODULES = ("wp", "param", "arm", "mode", "cmdlong")

T = TypeVar("T")

class Tap:
    """A UDP relay between the autopilot and a client that records what the client
    sends (decoded), so that a test can check the client's exact commands.

    The autopilot sends to ``url`` (``udpout:127.0.0.1:<tap port>``); the tap forwards
    to the client listening on 127.0.0.1:`client_port` and back. Both sockets are bound
    to 127.0.0.1.
    """

    def __init__(self, client_port: int):
        from autopilot.links.mavlink import mavlink
        self._vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._vehicle.bind(("127.0.0.1", 0))
        self._client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._client.bind(("127.0.0.1", 0))
        self.port = self._vehicle.getsockname()[1]
        self._client_addr = ("127.0.0.1", client_port)
        self._vehicle_addr = None
        self._parser = mavlink.MAVLink(None)
        self._parser.robust_parsing = True
        self.sent: list[tuple[float, object]] = []     # (wall time, message) from the client
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="client-tap", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        return f"udpout:127.0.0.1:{self.port}"

    def messages(self, kind: str | None = None, since: float = -math.inf) -> list:
        """What the client sent (of `kind`), from wall time `since` on."""
        with self._lock:
            return [m for t, m in self.sent
                    if t >= since and (kind is None or m.get_type() == kind)]

    def commands(self, command: int, since: float = -math.inf) -> list:
        """Every COMMAND_LONG / COMMAND_INT the client sent with this MAV_CMD."""
        return [m for m in self.messages(since=since)
                if m.get_type() in ("COMMAND_LONG", "COMMAND_INT") and m.command == command]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self._vehicle.close()
        self._client.close()

    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self._vehicle, selectors.EVENT_READ, "vehicle")
        sel.register(self._client, selectors.EVENT_READ, "client")
        while not self._stop.is_set():
            for key, _ in sel.select(0.1):
                try:
                    data, addr = key.fileobj.recvfrom(65535)
                    if key.data == "vehicle":
                        self._vehicle_addr = addr
                        self._client.sendto(data, self._client_addr)
                    else:
                        if self._vehicle_addr is not None:
                            self._vehicle.sendto(data, self._vehicle_addr)
                        self._record(data)
                except OSError:
                    pass   # the client is not up yet, or gone
        sel.close()

    def _record(self, data: bytes) -> None:
        try:
            msgs = self._parser.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - a bad datagram is the autopilot's to count
            return
        now = time.monotonic()
        with self._lock:
            self.sent.extend((now, m) for m in msgs if m.get_type() != "BAD_DATA")


# ----------------------------------------------------------------------- MAVProxy
class MavProxy:
    """MAVProxy as a child of `stack`, listening on ``udpin:127.0.0.1:port``.

    Create it before the Stack starts (the port goes into ``extra_gcs_urls``)::

        mp = MavProxy(tmp_path / "mavproxy")
        with Stack(tmp_path, extra_gcs_urls=[mp.url]) as stack:
            mp.start(stack)
            mp.expect(r"online system 1")
            mp.send("wp load mission.waypoints")
    """

    def __init__(self, workdir: Path, modules: Sequence[str] = MAVPROXY_MODULES,
                 extra_args: Sequence[str] = (), name: str = "mavproxy"):
        self.dir = Path(workdir)
        self.port = free_udp_port()
        self.modules = tuple(modules)
        self.extra_args = list(extra_args)
        self.name = name
        self.log_path = self.dir / f"{name}.log"
        self.fifo = self.dir / f"{name}.stdin"
        self._fd: int | None = None
        self.stack: Stack | None = None
        self.argv: list[str] = []

    @property
    def url(self) -> str:
        """The autopilot's ``--gcs`` link to this MAVProxy."""
        return f"udpout:127.0.0.1:{self.port}"

    def start(self, stack: Stack) -> None:
        self.stack = stack
        self.dir.mkdir(parents=True, exist_ok=True)
        os.mkfifo(self.fifo)
        # Our end first, read-write: the child's open() of the FIFO then never blocks,
        # and the child sees EOF (and quits) only once we close it.
        self._fd = os.open(self.fifo, os.O_RDWR)
        self.argv = [sys.executable, str(MAVPROXY), "--master", f"udpin:127.0.0.1:{self.port}",
                     "--state-basedir", str(self.dir),
                     "--default-modules", ",".join(self.modules), *self.extra_args]
        env = dict(os.environ, HOME=str(self.dir), MPLBACKEND="Agg", PYTHONUNBUFFERED="1")
        env.pop("DISPLAY", None)
        env.pop("WAYLAND_DISPLAY", None)
        # sh: $0 = the FIFO, $1 = the folder (cwd), the rest = MAVProxy's command line
        wrapper = ["/bin/sh", "-c", 'cd "$1" && shift && exec "$@" < "$0"',
                   str(self.fifo), str(self.dir), *self.argv]
        stack.children.start(self.name, wrapper, self.log_path, env=env)

    def send(self, command: str) -> int:
        """Type one command line; returns the log offset before it (for ``expect``)."""
        assert self._fd is not None, "start() first"
        mark = self.mark()
        os.write(self._fd, (command.rstrip("\n") + "\n").encode())
        return mark

    def close_stdin(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def output(self, since: int = 0) -> str:
        try:
            with open(self.log_path, "rb") as f:
                f.seek(since)
                return f.read().decode(errors="replace")
        except FileNotFoundError:
            return ""

    def mark(self) -> int:
        try:
            return self.log_path.stat().st_size
        except FileNotFoundError:
            return 0

    def expect(self, pattern: str, timeout_s: float = 10.0, since: int = 0,
               poll: Callable[[], None] | None = None) -> re.Match:
        """The first match of regex `pattern` in MAVProxy's output after offset `since`,
        waiting up to `timeout_s` (wall); the stack's watcher is polled meanwhile."""
        regex = re.compile(pattern, re.MULTILINE)
        if poll is None and self.stack is not None and self.stack.gcs is not None:
            poll = lambda: self.stack.gcs.recv(0.02)  # noqa: E731
        found: list[re.Match] = []

        def seen() -> bool:
            m = regex.search(self.output(since))
            if m:
                found.append(m)
            return m is not None
        try:
            wait_until(seen, timeout_s, f"MAVProxy to print /{pattern}/", poll=poll)
        except AssertionError as e:
            tail = self.output(since)[-3000:]
            raise AssertionError(f"{e}; MAVProxy printed since:\n{tail}") from None
        return found[0]

    def command(self, command: str, pattern: str, timeout_s: float = 10.0) -> re.Match:
        """Send `command`, then wait for `pattern` in what MAVProxy prints after it."""
        return self.expect(pattern, timeout_s, since=self.send(command))


def read_wpl_items(path: Path) -> list:
    """Every row of a QGC WPL 110 file as pymavlink's mavwp reads it (MISSION_ITEM
    messages, row 0 = home included): what MAVProxy's ``wp load`` uploads."""
    from pymavlink import mavwp
    loader = mavwp.MAVWPLoader()
    loader.load(str(path))
    return [loader.wp(i) for i in range(loader.count())]


# ------------------------------------------------------------------------- MAVSDK
def mavsdk_server_path() -> Path:
    """The mavsdk_server binary inside the installed mavsdk-grpc wheel."""
    import mavsdk_grpc
    return Path(mavsdk_grpc.__file__).parent / "bin" / "mavsdk_server"


async def within(awaitable: Awaitable[T], timeout_s: float, what: str) -> T:
    """`awaitable` with a timeout that fails the test with a message saying what hung."""
    try:
        return await asyncio.wait_for(awaitable, timeout_s)
    except asyncio.TimeoutError:
        raise AssertionError(f"timed out after {timeout_s:g} s: {what}") from None


_LOOP: asyncio.AbstractEventLoop | None = None


def run_async(main: Callable[[], Awaitable[T]], timeout_s: float) -> T:
    """Run `main()` to completion, the whole of it bounded by `timeout_s` (wall).

    One event loop serves every call in the process: grpc.aio (MAVSDK's transport) binds
    its completion-queue poller to the first loop it runs in, and a later
    ``asyncio.run`` loop gets "Event loop is closed" errors from it."""
    global _LOOP
    if _LOOP is None or _LOOP.is_closed():
        _LOOP = asyncio.new_event_loop()
    asyncio.set_event_loop(_LOOP)
    return _LOOP.run_until_complete(within(main(), timeout_s, "the whole MAVSDK test body"))


async def first(stream, condition: Callable[[object], bool], timeout_s: float, what: str,
                seen: list | None = None):
    """The first item of async generator `stream` meeting `condition`, within `timeout_s`
    (every item looked at is appended to `seen`)."""
    async def scan():
        async for item in stream:
            if seen is not None:
                seen.append(item)
            if condition(item):
                return item
        raise AssertionError(f"stream ended before {what}")
    try:
        return await within(scan(), timeout_s, what)
    finally:
        await stream.aclose()


async def pump(gcs) -> None:
    """Keep reading the stack's watcher (GcsClient) while an asyncio test runs: every
    message lands in ``gcs.received`` and its socket never fills up and drops."""
    while True:
        while gcs.recv(0.001) is not None:   # (0.0 would return before reading)
            pass
        await asyncio.sleep(0.02)


async def watched(gcs, types: str | Sequence[str], since: float, timeout_s: float,
                  condition: Callable | None = None, what: str = ""):
    """The first message of `types` (meeting `condition`) the watcher received at or
    after wall time `since`, waiting up to `timeout_s` (needs ``pump`` running)."""
    types = {types} if isinstance(types, str) else set(types)
    deadline = time.monotonic() + timeout_s
    while True:
        for t, m in list(gcs.received):
            if t >= since and m.get_type() in types and (condition is None or condition(m)):
                return m
        if time.monotonic() > deadline:
            raise AssertionError(f"the watcher saw no {'/'.join(sorted(types))} {what} "
                                 f"within {timeout_s:g} s")
        await asyncio.sleep(0.02)


class MavsdkClient:
    """mavsdk_server (a child of the stack) + a ``mavsdk_grpc.System`` talking to it.

    Create before the Stack (the port goes into ``extra_gcs_urls``)::

        sdk = MavsdkClient(tmp_path)
        with Stack(tmp_path, extra_gcs_urls=[sdk.url]) as stack:
            sdk.start(stack)                     # mavsdk_server up, vehicle discovered
            async def body():
                drone = await sdk.attach()       # a System in this event loop
                try:
                    ...
                finally:
                    await sdk.close()
            run_async(body, 60)
    """

    def __init__(self, workdir: Path, system_address: str | None = None,
                 name: str = "mavsdk_server", tap: bool = False):
        self.dir = Path(workdir)
        self.port = free_udp_port()
        #: With `tap`, the autopilot sends to a Tap that records what MAVSDK sends.
        self.tap = Tap(self.port) if tap else None
        self.system_address = system_address or f"udpin://127.0.0.1:{self.port}"
        self.name = name
        self.log_path = self.dir / f"{name}.log"
        self.grpc_port: int | None = None
        self.grpc_bind: str | None = None
        self.argv: list[str] = []
        self.system = None
        self._managers: list = []

    @property
    def url(self) -> str:
        """The autopilot's ``--gcs`` link to this client (or to its tap)."""
        return self.tap.url if self.tap is not None else f"udpout:127.0.0.1:{self.port}"

    def close_tap(self) -> None:
        if self.tap is not None:
            self.tap.close()

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def start(self, stack: Stack, timeout_s: float = 20.0) -> int:
        """Start mavsdk_server as a child of `stack` and wait until it has discovered the
        vehicle and opened its gRPC port (from its log); returns that port."""
        self.argv = [str(mavsdk_server_path()), "-p", "0", "--sysid", "245", "--compid", "190",
                     self.system_address]
        stack.children.start(self.name, self.argv, self.log_path)
        regex = re.compile(r"Server set to listen on (\S+):(\d+)")
        deadline = time.monotonic() + timeout_s
        while (m := regex.search(self.log())) is None:
            stack.children.check()
            if time.monotonic() > deadline:
                raise AssertionError(f"mavsdk_server opened no gRPC port within {timeout_s:g} s"
                                     f" (no vehicle discovered?); its log:\n{self.log()[-2000:]}")
            stack.gcs.recv(0.05)
        self.grpc_bind, self.grpc_port = m.group(1), int(m.group(2))
        return self.grpc_port

    async def attach(self, timeout_s: float = 10.0):
        """A ``mavsdk_grpc.System`` connected to the running mavsdk_server, bound to the
        running event loop (one per ``asyncio.run``; ``close()`` it before the loop ends)."""
        import mavsdk_grpc.system as system_module
        from mavsdk_grpc import System
        assert self.grpc_port is not None, "start() first"
        self.system = System(mavsdk_server_address="127.0.0.1", port=self.grpc_port)
        # System keeps no handle on its gRPC channel: catch the plugin manager that
        # owns it, so that close() can close it inside this event loop.
        real = system_module.AsyncPluginManager
        managers = self._managers

        class Keep:
            @staticmethod
            async def create(host, port):
                manager = await real.create(host=host, port=port)
                managers.append(manager)
                return manager
        system_module.AsyncPluginManager = Keep
        try:
            await within(self.system.connect(), timeout_s, "System.connect() to mavsdk_server")
        finally:
            system_module.AsyncPluginManager = real
        return self.system

    async def close(self) -> None:
        """Close the gRPC channel (mavsdk_server itself stops with the stack's children)."""
        self.system = None
        while self._managers:
            try:
                await asyncio.wait_for(self._managers.pop().channel.close(), 2.0)
            except Exception:  # noqa: BLE001 - closing is best effort
                pass

    def run(self, stack: Stack, body: Callable[[object], Awaitable[T]],
            timeout_s: float = 30.0) -> T:
        """``await body(system)`` in a fresh event loop with a System attached and the
        stack's watcher pumped, all within `timeout_s`; the gRPC channel closed after."""
        async def main():
            # The pump also checks the children (GcsClient's idle hook): if one exits
            # (ChildExited), the body is cancelled and that is the test's error.
            pumping = asyncio.ensure_future(pump(stack.gcs))
            flying = None
            try:
                system = await self.attach()
                flying = asyncio.ensure_future(body(system))
                await asyncio.wait({flying, pumping}, return_when=asyncio.FIRST_COMPLETED)
                if pumping.done():
                    flying.cancel()
                    pumping.result()
                return flying.result()
            finally:
                for task in (flying, pumping):
                    if task is not None and not task.done():
                        task.cancel()
                await self.close()
        return run_async(main, timeout_s)
