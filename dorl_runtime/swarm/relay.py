"""A delaying TCP relay between one agent and the router, for kernels without netem.

Where `tc netem` is missing, a `delay` fault cannot be put on the veth itself. Agents that a plan
will delay then connect to a relay instead of the router: the relay listens inside the router's
network namespace on the agent's own veth address (so the agent's traffic still crosses its
link and is counted there), forwards to the router over that namespace's loopback, and holds
every chunk it forwards for the current delay, in both directions. With delay 0 it is a plain
forwarder. The delay is added to the agent's byte stream rather than to single frames — for
EPOS's small messages the effect on timing is the same: each message arrives that much later.

Sockets are created inside a namespace by a short-lived thread that enters it with setns(2)
(a socket stays in the namespace it was made in), then served by the caller's asyncio loop.
"""

from __future__ import annotations

import asyncio
import ctypes
import os
import socket
import threading
import time
from collections import deque

_CLONE_NEWNET = 0x40000000


def socket_in_netns(netns: str, make):
    """Run `make()` (which creates a socket) on a thread that has entered `netns`."""
    out: list = []
    err: list = []

    def run() -> None:
        libc = ctypes.CDLL(None, use_errno=True)
        fd = os.open(f"/var/run/netns/{netns}", os.O_RDONLY)
        try:
            if libc.setns(fd, _CLONE_NEWNET) != 0:
                e = ctypes.get_errno()
                raise OSError(e, f"setns({netns}): {os.strerror(e)}")
            out.append(make())
        except BaseException as exc:  # handed to the caller's thread
            err.append(exc)
        finally:
            os.close(fd)

    t = threading.Thread(target=run, name=f"netns-{netns}")
    t.start()
    t.join()
    if err:
        raise err[0]
    return out[0]


class DelayRelay:
    """agent → (listen address in `netns`) → router at `upstream` in the same namespace."""

    def __init__(self, netns: str, listen: tuple[str, int], upstream: tuple[str, int]) -> None:
        self.netns = netns
        self.listen = listen
        self.upstream = upstream
        self.delay_s = 0.0
        self._server: asyncio.AbstractServer | None = None
        self._tasks: set[asyncio.Task] = set()
        self._writers: set[asyncio.StreamWriter] = set()

    async def start(self) -> None:
        def make_listener():
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind(self.listen)
            s.listen(16)
            s.setblocking(False)
            return s

        sock = socket_in_netns(self.netns, make_listener)
        self._server = await asyncio.start_server(self._serve, sock=sock)

    def set_delay(self, delay_ms: float) -> None:
        self.delay_s = max(0.0, delay_ms / 1000.0)

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        # No Nagle on either side: with delayed ACKs it adds 40 ms to small messages.
        writer.get_extra_info("socket").setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

        def make_upstream():
            s = socket.create_connection(self.upstream, timeout=5)
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            s.setblocking(False)
            return s

        try:
            up = await asyncio.get_running_loop().run_in_executor(None, socket_in_netns, self.netns, make_upstream)
            up_reader, up_writer = await asyncio.open_connection(sock=up)
        except OSError:
            writer.close()
            return
        self._writers |= {writer, up_writer}
        a = asyncio.create_task(self._pump(reader, up_writer))
        b = asyncio.create_task(self._pump(up_reader, writer))
        self._tasks |= {a, b}
        try:
            await asyncio.wait({a, b}, return_when=asyncio.FIRST_COMPLETED)
        except asyncio.CancelledError:
            pass  # the loop is shutting down: a connection handler just ends
        finally:
            for t in (a, b):
                t.cancel()
            for w in (writer, up_writer):
                w.close()
                self._writers.discard(w)
            self._tasks -= {a, b}

    async def _pump(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        """Forward chunks in order, each no earlier than `delay` after it arrived."""
        pending: deque[tuple[float, bytes]] = deque()
        arrived = asyncio.Event()
        eof = False

        async def read() -> None:
            nonlocal eof
            while True:
                chunk = await reader.read(65536)
                if not chunk:
                    eof = True
                    arrived.set()
                    return
                pending.append((time.monotonic() + self.delay_s, chunk))
                arrived.set()

        rt = asyncio.create_task(read())
        try:
            while True:
                if not pending:
                    if eof:
                        return
                    arrived.clear()
                    await arrived.wait()
                    continue
                due, chunk = pending[0]
                wait = due - time.monotonic()
                if wait > 0:
                    await asyncio.sleep(wait)
                pending.popleft()
                writer.write(chunk)
                await writer.drain()
        finally:
            rt.cancel()

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
        for t in list(self._tasks):
            t.cancel()
        for w in list(self._writers):
            w.close()
        self._tasks.clear()
        self._writers.clear()
