"""The device simulator as a TCP server on loopback: PI's client connects as to a controller.

:class:`DeviceServer` accepts any number of connections (PIPython's ``PISocket``, a raw
socket, ``telnet``); every connection talks to the same :class:`~studio.device.simulator.
SimulatedController`, one command at a time (a lock serialises them, as a controller's single
command interpreter does).  Received bytes are split into commands at LF (and at the
single-character commands such as ``chr(24)``, which come without one); each query's answer is
sent back whole.  :func:`serve_forever` is ``studio device-sim``.
"""

from __future__ import annotations

import socket
import socketserver
import threading

from studio.device.simulator import SimulatedController, split_commands

__all__ = ["DeviceServer", "serve_forever", "DEFAULT_PORT"]

#: PI's TCP port of its controllers
DEFAULT_PORT = 50000
#: bytes read per receive call
_CHUNK = 65536


class _Handler(socketserver.BaseRequestHandler):
    """One connection: read commands, answer the queries, until the client closes."""

    def handle(self):
        server: DeviceServer = self.server.owner
        sock = self.request
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        pending = ""
        while True:
            try:
                data = sock.recv(_CHUNK)
            except OSError:
                return
            if not data:
                return
            commands, pending = split_commands(pending + data.decode("latin-1"))
            for line in commands:
                answer = server.answer(line)
                if answer is not None:
                    try:
                        sock.sendall(answer.encode("latin-1", errors="replace"))
                    except OSError:
                        return


class _TCPServer(socketserver.ThreadingTCPServer):
    daemon_threads = True
    allow_reuse_address = True


class DeviceServer:
    """A :class:`~studio.device.simulator.SimulatedController` served over TCP.

    Parameters
    ----------
    controller : SimulatedController
    host : str
        Address to listen on (loopback by default: the simulator has no access control).
    port : int
        TCP port; 0 picks a free one (see :attr:`address`).

    Examples
    --------
    >>> with DeviceServer(SimulatedController(problem)) as server:   # doctest: +SKIP
    ...     host, port = server.address
    ...     dev = GCSDevice(gateway=PISocket(host, port))
    """

    def __init__(self, controller: SimulatedController, host: str = "127.0.0.1", port: int = 0):
        self.controller = controller
        self.lock = threading.Lock()
        self._server = _TCPServer((host, int(port)), _Handler, bind_and_activate=True)
        self._server.owner = self
        self._thread: threading.Thread | None = None

    @property
    def address(self) -> tuple[str, int]:
        """``(host, port)`` the server listens on."""
        host, port = self._server.server_address[:2]
        return str(host), int(port)

    def answer(self, line: str) -> str | None:
        """The controller's answer to one command line (serialised over the connections)."""
        with self.lock:
            return self.controller.handle(line)

    def start(self) -> "DeviceServer":
        """Serve in a background (daemon) thread; returns ``self``."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._server.serve_forever,
                                            kwargs={"poll_interval": 0.05}, daemon=True,
                                            name="device-simulator-server")
            self._thread.start()
        return self

    def serve_forever(self) -> None:
        """Serve in the calling thread until :meth:`close` (from another thread) or Ctrl-C."""
        self._server.serve_forever(poll_interval=0.05)

    def close(self) -> None:
        """Stop serving and release the port (open connections end with it)."""
        if self._thread is not None:
            self._server.shutdown()
            self._thread.join()
            self._thread = None
        self._server.server_close()

    def __enter__(self) -> "DeviceServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()


def serve_forever(problem, port: int = DEFAULT_PORT, *, host: str = "127.0.0.1",
                  scenario: int = 0, seed: int | None = None,
                  max_table_points: int | None = None, max_record_points: int | None = None,
                  realtime: bool = True, announce=None) -> None:
    """Serve a simulated controller of ``problem`` until interrupted (KeyboardInterrupt).

    Parameters
    ----------
    problem : studio.problem.Problem
    port : int
        TCP port (0: a free one).
    host : str
    scenario, seed, max_table_points, max_record_points, realtime
        As :class:`~studio.device.simulator.SimulatedController`.
    announce : callable, optional
        Called with the :class:`DeviceServer` once it listens (before serving).
    """
    controller = SimulatedController(problem, scenario=scenario, seed=seed,
                                     max_table_points=max_table_points,
                                     max_record_points=max_record_points, realtime=realtime)
    server = DeviceServer(controller, host=host, port=port)
    try:
        if announce is not None:
            announce(server)
        server.serve_forever()
    finally:
        server.close()
