"""Serving a rerun stream over gRPC: localhost by default, a checked port, a memory limit.

rerun's ``GrpcServerSink`` hosts the message proxy that viewers connect to
(``rerun rerun+http://127.0.0.1:PORT/proxy``). It buffers everything logged so that late viewers
get the whole recording, up to ``server_memory_limit`` (then the oldest temporal data is dropped;
static data never is). Left to itself it binds every interface (0.0.0.0) with no authentication,
logs "Address already in use" and carries on when the port is taken, and stops serving as soon as
its recording stream is garbage-collected. ``start_server`` binds 127.0.0.1 unless told otherwise,
refuses a taken port with one line, and checks that the server really listens before returning.

    options = ServeOptions(port=0)                # any free port on 127.0.0.1
    sink, url = start_server(options)             # raises ServeError when it cannot listen
    rec.set_sinks(sink, default_blueprint=...)
    wait_for_stop()                               # until Ctrl-C or SIGTERM
    rec.disconnect()      # the server stops once no viewer is connected (or the process exits)
"""

from __future__ import annotations

import ipaddress
import re
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any

from inseg_log.errors import ConfigError, InsegError

#: rerun's conventional proxy port, used by default when it is free.
DEFAULT_PORT = 9876
DEFAULT_BIND = "127.0.0.1"
#: Default ``server_memory_limit``: what the server buffers for late viewers at most.
DEFAULT_MEMORY_LIMIT = "1GiB"


class ServeError(InsegError):
    """The gRPC server cannot listen on the asked address and port."""

    exit_code = 1


@dataclass(frozen=True)
class ServeOptions:
    """Where and how the gRPC server listens.

    Attributes:
        bind: IP address to listen on (127.0.0.1: this machine only).
        port: TCP port; None = 9876 when free, else a free port the OS picks; 0 = a free port.
        memory_limit: rerun ``server_memory_limit`` ("1GiB", "500MB", "25%" of the RAM).
    """

    bind: str = DEFAULT_BIND
    port: int | None = None
    memory_limit: str = DEFAULT_MEMORY_LIMIT

    @property
    def loopback(self) -> bool:
        return ipaddress.ip_address(self.bind).is_loopback


def check_bind(address: str) -> str:
    """``address`` if it is an IP address literal, else a ``ConfigError`` (exit 2)."""
    try:
        ipaddress.ip_address(address)
    except ValueError:
        raise ConfigError(
            f"--bind {address!r}: expected an IP address (127.0.0.1, ::1, 0.0.0.0)"
        ) from None
    return address


_MEMORY_LIMIT = re.compile(r"^\d+(\.\d+)?(%|[KMGT]i?B|B)$")


def check_memory_limit(text: str) -> str:
    """``text`` if rerun accepts it as a memory limit ("1GiB", "500MB", "25%"), else ConfigError."""
    if not _MEMORY_LIMIT.match(text.strip()):
        raise ConfigError(
            f"--server-memory-limit {text!r}: expected a size such as 1GiB, 500MB or 25%"
        )
    return text.strip()


def _family(address: str) -> socket.AddressFamily:
    return socket.AF_INET6 if ipaddress.ip_address(address).version == 6 else socket.AF_INET


def port_free(address: str, port: int) -> bool:
    """Whether a TCP listener could bind ``address:port`` now."""
    with socket.socket(_family(address), socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as rerun's (tokio) listener
        try:
            probe.bind((address, port))
        except OSError:
            return False
    return True


def free_port(address: str = DEFAULT_BIND) -> int:
    """A port the OS reports free on ``address`` (free now; another process may take it later)."""
    with socket.socket(_family(address), socket.SOCK_STREAM) as probe:
        probe.bind((address, 0))
        return int(probe.getsockname()[1])


def resolve_port(options: ServeOptions) -> int:
    """The port to listen on: the asked one if free (else ``ServeError``), or a free one."""
    address = check_bind(options.bind)
    if options.port is None:
        return DEFAULT_PORT if port_free(address, DEFAULT_PORT) else free_port(address)
    if options.port == 0:
        return free_port(address)
    if not 0 < options.port < 65536:
        raise ConfigError(f"--port {options.port}: expected 1..65535 (or 0 for a free port)")
    if not port_free(address, options.port):
        raise ServeError(
            f"port {options.port} on {address} is already in use; pick another with --port "
            "(--port 0 for any free port)"
        )
    return options.port


def wait_listening(address: str, port: int, timeout: float = 10.0) -> bool:
    """Whether a TCP connection to ``address:port`` succeeds within ``timeout`` seconds."""
    target = "127.0.0.1" if address == "0.0.0.0" else "::1" if address == "::" else address
    deadline = time.monotonic() + timeout
    while True:
        try:
            with socket.create_connection((target, port), timeout=0.5):
                return True
        except OSError:
            if time.monotonic() > deadline:
                return False
            time.sleep(0.05)


def server_url(address: str, port: int) -> str:
    """The URL a viewer on this machine connects to."""
    host = address
    if address == "0.0.0.0":
        host = "127.0.0.1"
    elif address == "::":
        host = "::1"
    if ":" in host:
        host = f"[{host}]"
    return f"rerun+http://{host}:{port}/proxy"


def exposure_warning(address: str) -> str | None:
    """The one-line warning for a non-loopback bind address (None on loopback)."""
    if ipaddress.ip_address(address).is_loopback:
        return None
    where = "every network this machine is on" if address in ("0.0.0.0", "::") else address
    return (
        f"warning: serving on {address}: the recording (camera images included) is readable "
        f"by anyone who can reach {where}, with no authentication"
    )


class StartedServer:
    """A gRPC server sink, its URL and the startup line printed for it."""

    def __init__(self, sink: Any, address: str, port: int, memory_limit: str) -> None:
        self.sink, self.address, self.port, self.memory_limit = sink, address, port, memory_limit
        self.url = server_url(address, port)

    def startup_line(self) -> str:
        return (
            f"serving on {self.url} (bound to {self.address}:{self.port}, server memory limit "
            f"{self.memory_limit}); connect with: rerun {self.url}"
        )


def make_server_sink(options: ServeOptions) -> StartedServer:
    """A ``GrpcServerSink`` for ``options`` (not listening until ``rec.set_sinks``)."""
    memory_limit = check_memory_limit(options.memory_limit)
    port = resolve_port(options)
    # rerun joins "ip:port" as given: an IPv6 address needs its brackets.
    host = f"[{options.bind}]" if _family(options.bind) == socket.AF_INET6 else options.bind
    try:
        import rerun as rr  # here, not at import: the CLI builds its parser from this module

        sink = rr.GrpcServerSink(host, port, server_memory_limit=memory_limit)
    except (RuntimeError, ValueError) as exc:
        raise ServeError(f"cannot serve on {options.bind}:{port}: {exc}") from None
    return StartedServer(sink, options.bind, port, memory_limit)


def confirm_listening(server: StartedServer, file: Any = None) -> None:
    """After ``set_sinks``: check the server listens and print the warning and startup line.

    Raises:
        ServeError: nothing listens on the port (rerun could not bind it).
    """
    file = file or sys.stderr
    if not wait_listening(server.address, server.port):
        raise ServeError(
            f"the rerun gRPC server did not start on {server.address}:{server.port} "
            "(port taken meanwhile, or an address this machine does not have)"
        )
    warning = exposure_warning(server.address)
    if warning:
        print(warning, file=file)
    print(server.startup_line(), file=file, flush=True)


def wait_for_stop(message: str | None = None, file: Any = None) -> int:
    """Block until SIGINT (Ctrl-C) or SIGTERM; returns the signal number received.

    Installs handlers for both signals for the duration and restores the previous ones.
    """
    if message:
        print(message, file=file or sys.stderr, flush=True)
    stop = threading.Event()
    got: list[int] = []

    def handler(signum: int, _frame: Any) -> None:
        got.append(signum)
        stop.set()

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        while not stop.wait(0.2):
            pass
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)
    return got[0]
