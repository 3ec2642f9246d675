"""A pausable TCP proxy for fault injection in tests (stdlib threads only).

proxy = TcpProxy("127.0.0.1", server_port)
proxy.start()
client = make_client(proxy.endpoint)   # talks to the server through the proxy
proxy.refuse()                          # listener closed, live connections reset: "server is down"
proxy.restore()                         # listening again on the same port
proxy.stop()
"""

from __future__ import annotations

import contextlib
import socket
import struct
import threading
from types import TracebackType

_BUF = 256 * 1024


def _reset(sock: socket.socket) -> None:
    """Close ``sock`` with an RST (SO_LINGER 0), so the peer sees 'connection reset', not a clean EOF."""
    with contextlib.suppress(OSError):
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    with contextlib.suppress(OSError):
        sock.close()


class TcpProxy:
    """Forward 127.0.0.1:<port> to ``target_host:target_port``; can refuse and restore service."""

    def __init__(self, target_host: str, target_port: int, port: int = 0) -> None:
        """Bind the listening port now (``port`` 0 picks a free one), so ``.port`` is known before start."""
        self.target = (target_host, target_port)
        self._lock = threading.Lock()
        self._conns: set[socket.socket] = set()
        self._listener: socket.socket | None = None
        self._accept_thread: threading.Thread | None = None
        self._running = False
        self._listener = self._listen(port)
        self.port: int = self._listener.getsockname()[1]

    @property
    def endpoint(self) -> str:
        """``http://127.0.0.1:<port>``."""
        return f"http://127.0.0.1:{self.port}"

    def _listen(self, port: int) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", port))
        s.listen(128)
        s.settimeout(0.05)  # accept() polls so refuse()/stop() never wait on a blocked accept
        return s

    def start(self) -> TcpProxy:
        """Start accepting and forwarding connections."""
        with self._lock:
            if self._running:
                return self
            if self._listener is None:
                self._listener = self._listen(self.port)
            self._running = True
            listener = self._listener
        self._accept_thread = threading.Thread(
            target=self._accept_loop, args=(listener,), name=f"tcp-proxy-{self.port}", daemon=True
        )
        self._accept_thread.start()
        return self

    def _accept_loop(self, listener: socket.socket) -> None:
        while True:
            with self._lock:
                if not self._running or self._listener is not listener:
                    return
            try:
                client, _ = listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            client.settimeout(None)
            try:
                upstream = socket.create_connection(self.target, timeout=5)
                upstream.settimeout(None)
            except OSError:
                _reset(client)
                continue
            with self._lock:
                if not self._running or self._listener is not listener:
                    _reset(client)
                    _reset(upstream)
                    return
                self._conns.update((client, upstream))
            pending = [2]  # pump threads of this pair still running
            for src, dst in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pump, args=(src, dst, pending), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket, pending: list[int]) -> None:
        try:
            while True:
                data = src.recv(_BUF)
                if not data:
                    break
                dst.sendall(data)
        except OSError:
            pass
        # Half-close toward dst so the other direction can finish; close the pair once both ended.
        with contextlib.suppress(OSError):
            dst.shutdown(socket.SHUT_WR)
        with self._lock:
            pending[0] -= 1
            last = pending[0] == 0
            if last:
                self._conns.discard(src)
                self._conns.discard(dst)
        if last:
            for s in (src, dst):
                with contextlib.suppress(OSError):
                    s.close()

    def _drop_all(self) -> None:
        with self._lock:
            listener, self._listener = self._listener, None
            conns, self._conns = self._conns, set()
        if listener is not None:
            with contextlib.suppress(OSError):
                listener.close()
        for s in conns:
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
            _reset(s)
        thread = self._accept_thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=2)
        self._accept_thread = None

    def refuse(self) -> None:
        """Close the listener and reset every live connection: new connects get 'connection refused'."""
        with self._lock:
            was_running = self._running
        self._drop_all()
        with self._lock:
            self._running = was_running

    def restore(self) -> None:
        """Listen again on the same port and forward as before."""
        with self._lock:
            if self._listener is not None:
                return
            self._listener = self._listen(self.port)
            self._running = False
        self.start()

    def stop(self) -> None:
        """Stop forwarding, close the listener and all connections."""
        with self._lock:
            self._running = False
        self._drop_all()

    def __enter__(self) -> TcpProxy:
        return self.start()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()
