"""A TCP fan-out server for OpenIGTLink clients: one thread, non-blocking sockets, no Zenoh.

Why one thread with a selector, not a thread per client: a client that stops reading must never
slow the others nor the Zenoh side. Every send here is non-blocking; what a client has not taken
stays in its own buffer, and a client whose buffer grows past ``max_buffer`` bytes or that takes
nothing for ``stall_s`` seconds is dropped. ``broadcast`` only appends to an inbox and wakes the
loop, so a Zenoh callback returns at once whatever the clients do.

What a client sends is read and checked (``messages.Reader``); anything malformed closes that
connection with one log line, and the others are untouched.
"""

from __future__ import annotations

import contextlib
import logging
import selectors
import socket
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from ringlocd.service.igtl.messages import Incoming, ProtocolError, Reader

log = logging.getLogger(__name__)

MAX_BUFFER = 512 * 1024  # bytes a client may fall behind: ~15 s of 4 rings at 30 Hz
STALL_S = 2.0  # a client that takes nothing for this long while data waits is dropped
SEND_BUFFER = 64 * 1024  # the kernel's share of a client's backlog (SO_SNDBUF), so a stall shows
TICK_S = 0.05  # the loop wakes this often to check stalls even when nothing happens


@dataclass
class Client:
    """One connected client: its socket, what it still has to take, what it has sent so far."""

    sock: socket.socket
    peer: str
    out: bytearray = field(default_factory=bytearray)
    reader: Reader = field(default_factory=Reader)
    last_progress: float = field(default_factory=time.monotonic)
    sent: int = 0


class FanOutServer:
    """Serves every connected client the same byte stream, each at its own pace.

    ``greeting()`` gives the messages a new client gets at once (the latest state);
    ``answer(incoming)`` the reply to one message a client sent (a GET_ query), or nothing.
    """

    def __init__(
        self,
        host: str,
        port: int,
        greeting: Callable[[], list[bytes]],
        answer: Callable[[Incoming], list[bytes]],
        max_buffer: int = MAX_BUFFER,
        stall_s: float = STALL_S,
    ) -> None:
        self._greeting, self._answer = greeting, answer
        self._max_buffer, self._stall_s = max_buffer, stall_s
        self._listener = socket.create_server((host, port), reuse_port=False, backlog=16)
        self._listener.setblocking(False)
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._sel = selectors.DefaultSelector()
        self._sel.register(self._listener, selectors.EVENT_READ, "listen")
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._inbox: list[bytes] = []
        self._lock = threading.Lock()
        self._clients: dict[int, Client] = {}
        self.dropped = 0  # clients dropped for not reading or for bad input
        self.failed = False  # the loop stopped on an error of its own

    @property
    def address(self) -> tuple[str, int]:
        """The (host, port) the server listens on (port 0 asks the kernel for a free one)."""
        host, port = self._listener.getsockname()[:2]
        return str(host), int(port)

    @property
    def client_count(self) -> int:
        return len(self._clients)

    def broadcast(self, chunks: list[bytes]) -> None:
        """Queue ``chunks`` for every client (thread-safe, never blocks)."""
        with self._lock:
            self._inbox.extend(chunks)
        # A full wake pipe already wakes the loop; a closed one means the server has stopped.
        with contextlib.suppress(OSError):
            self._wake_w.send(b"x")

    def serve(self, stop: threading.Event) -> None:
        """Run the loop until ``stop`` is set, then close every connection."""
        try:
            while not stop.is_set():
                for key, events in self._sel.select(TICK_S):
                    self._guarded(key, events)
                self._fan_out()
                self._flush_all()
        except Exception:
            # Not one client's fault: the server cannot go on, and a bridge that serves nobody
            # must not look alive. The caller sees ``failed`` and exits non-zero (systemd restarts).
            log.exception("igtl: the server loop failed")
            self.failed = True
            stop.set()
        finally:
            self.close()

    def _guarded(self, key: selectors.SelectorKey, events: int) -> None:
        """One event; an error while serving one client drops that client, not the server."""
        try:
            self._on_event(key, events)
        except Exception as exc:
            client = self._clients.get(key.fd) if key.data == "client" else None
            if client is None:
                raise
            log.exception("igtl: serving client %s failed", client.peer)
            self._drop(client, f"internal error: {exc}")

    def close(self) -> None:
        """Close every client and the listening socket (idempotent)."""
        for client in list(self._clients.values()):
            self._drop(client, "")
        for s in (self._listener, self._wake_r, self._wake_w):
            with contextlib.suppress(KeyError, ValueError):
                self._sel.unregister(s)
            s.close()

    # --- events ----------------------------------------------------------------------------------
    def _on_event(self, key: selectors.SelectorKey, events: int) -> None:
        if key.data == "listen":
            self._accept()
        elif key.data == "wake":
            with contextlib.suppress(BlockingIOError):
                while self._wake_r.recv(4096):
                    pass
        else:
            client = self._clients.get(key.fd)
            if client is None:
                return
            if events & selectors.EVENT_READ:
                self._read(client)
            if events & selectors.EVENT_WRITE and key.fd in self._clients:
                self._flush(client)

    def _accept(self) -> None:
        try:
            sock, addr = self._listener.accept()
        except (BlockingIOError, ConnectionAbortedError):
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER)
        client = Client(sock, f"{addr[0]}:{addr[1]}")
        self._clients[sock.fileno()] = client
        self._sel.register(sock, selectors.EVENT_READ, "client")
        log.info("client %s connected (%d now)", client.peer, len(self._clients))
        self._queue(client, self._greeting())
        self._flush(client)

    def _read(self, client: Client) -> None:
        try:
            data = client.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self._drop(client, f"read failed: {exc}")
            return
        if not data:
            self._drop(client, "")  # it closed the connection: not an error
            return
        try:
            for message in client.reader.feed(data):
                self._queue(client, self._answer(message))
        except ProtocolError as why:
            self._drop(client, f"sent {why}")

    # --- sending ---------------------------------------------------------------------------------
    def _fan_out(self) -> None:
        with self._lock:
            chunks, self._inbox = self._inbox, []
        if chunks:
            for client in list(self._clients.values()):
                self._queue(client, chunks)

    def _queue(self, client: Client, chunks: list[bytes]) -> None:
        if not client.out:
            client.last_progress = time.monotonic()  # the stall clock starts with the backlog
        for chunk in chunks:
            client.out += chunk

    def _flush_all(self) -> None:
        now = time.monotonic()
        for client in list(self._clients.values()):
            if client.out:
                self._flush(client)
            if client.sock.fileno() < 0 or client.sock.fileno() not in self._clients:
                continue
            if len(client.out) > self._max_buffer:
                self._drop(client, f"not reading: {len(client.out)} bytes behind", abort=True)
            elif client.out and now - client.last_progress > self._stall_s:
                self._drop(
                    client, f"not reading: nothing taken for {self._stall_s:.1f} s", abort=True
                )

    def _flush(self, client: Client) -> None:
        try:
            n = client.sock.send(client.out) if client.out else 0
        except (BlockingIOError, InterruptedError):
            n = 0
        except OSError as exc:
            self._drop(client, f"write failed: {exc}")
            return
        if n:
            del client.out[:n]
            client.sent += n
            client.last_progress = time.monotonic()
        want = selectors.EVENT_READ | (selectors.EVENT_WRITE if client.out else 0)
        self._sel.modify(client.sock, want, "client")

    def _drop(self, client: Client, why: str, abort: bool = False) -> None:
        fd = client.sock.fileno()
        if self._clients.pop(fd, None) is None:
            return
        with contextlib.suppress(KeyError, ValueError):
            self._sel.unregister(client.sock)
        if abort:
            # A client that is not reading gets a reset, not a FIN: a FIN would queue behind the
            # backlog it is not reading, so it would never learn it was dropped, and the kernel
            # would keep the backlog for an orphaned socket.
            with contextlib.suppress(OSError):
                client.sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        client.sock.close()
        if why:
            self.dropped += 1
            log.warning("client %s dropped: %s", client.peer, why)
        else:
            log.info("client %s disconnected (%d left)", client.peer, len(self._clients))
