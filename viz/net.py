"""Where `kippo view` listens, said plainly: a free port found before the server starts (so a
host that is not this machine's, or no free port, is a one-line error rather than a server that
never comes up), the URLs it can really be reached at, and a warning when it is reachable from
other machines (viser has no authentication)."""

from __future__ import annotations

import errno
import ipaddress
import socket
import struct

from viz.data import ViewError

PORT_TRIES = 100  # ports tried upward from --port (viser itself moves on to the next free one)
_ALL = ("0.0.0.0", "", "::")


def free_port(host: str, port: int) -> int:
    """The first port from `port` upward (at most PORT_TRIES, never past 65535) that `host` can
    bind; ViewError when the host is not an address of this machine or none is free."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    last = min(65535, port + PORT_TRIES - 1)
    for p in range(port, last + 1):
        with socket.socket(family, socket.SOCK_STREAM) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the server's own socket (asyncio)
            try:
                s.bind((host, p))
                return p
            except socket.gaierror as e:
                raise ViewError(f"--host {host!r}: not a valid address ({e.strerror}); use 127.0.0.1 (this machine "
                                "only) or an address of this machine") from None
            except OSError as e:
                if e.errno == errno.EADDRINUSE:
                    continue
                if e.errno == errno.EADDRNOTAVAIL:
                    raise ViewError(f"--host {host}: not an address of this machine; use 127.0.0.1 (this machine "
                                    f"only) or one of {', '.join(interface_addresses()) or '127.0.0.1'}") from None
                raise ViewError(f"--host {host} --port {p}: cannot listen there ({e.strerror}); choose another "
                                "--port (above 1023 without root)") from None
    raise ViewError(f"--port {port}: ports {port}..{last} are all busy on {host}; stop what uses them or choose "
                    "another --port")


def interface_addresses() -> list[str]:
    """This machine's IPv4 addresses (every interface, loopback first), from the kernel."""
    import fcntl  # POSIX-only: imported here so that viz.net (and `kippo view`) still imports where it is missing

    out = []
    try:
        names = [n for _, n in socket.if_nameindex()]
    except OSError:  # pragma: no cover - no interfaces visible
        names = []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for name in names:
            try:
                req = struct.pack("256s", name.encode()[:15])
                addr = socket.inet_ntoa(fcntl.ioctl(s.fileno(), 0x8915, req)[20:24])  # SIOCGIFADDR
            except OSError:  # an interface without an IPv4 address
                continue
            if addr not in out:
                out.append(addr)
    return sorted(out, key=lambda a: (not ipaddress.ip_address(a).is_loopback, a))


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def listen_urls(host: str, port: int) -> list[str]:
    """The URLs the viewer answers at: one for a single address, every interface's for 0.0.0.0."""
    if host in _ALL:
        addrs = interface_addresses() or ["127.0.0.1"]
    else:
        addrs = [host]
    return [f"http://[{a}]:{port}" if ":" in a else f"http://{a}:{port}" for a in addrs]


def exposure_warning(host: str, port: int) -> str:
    """'' for a loopback host; else what binding it means (viser asks no password)."""
    if is_loopback(host):
        return ""
    where = "every interface" if host in _ALL else host
    return (f"serving on {where} without authentication: anyone who can reach this machine on port {port} can "
            "connect and watch; use --host 127.0.0.1 (the default) to keep it local")
