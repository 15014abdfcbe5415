"""Is there a Ray cluster at `--address`? A socket probe, before any run directory is made.

ray.init(address="host:port") with nothing listening there retries the cluster's GCS for
minutes, printing Ray's warnings, and never says what to do. A TCP connect to the same host and
port answers in milliseconds (refused) or a few seconds (a host that drops packets), so a wrong
address is a one-line error naming it and the fix. Ray itself is not imported here.
"""

from __future__ import annotations

import os
import socket

from kippo.errors import ConfigError

PROBE_TIMEOUT_S = 5.0
RAY_CURRENT_CLUSTER = "/tmp/ray/ray_current_cluster"  # where `ray start --head` writes its address


def _fix(address: str, why: str) -> ConfigError:
    return ConfigError(f"--address {address}: {why}; start a cluster with `ray start --head` (it prints the "
                       "address to give here), or drop --address to run the jobs on this machine")


def check_ray_address(address: str) -> None:
    """ConfigError unless a Ray cluster may be listening at `address` ("host:port",
    "ray://host:port", or "auto": the cluster `ray start` left on this machine)."""
    target = address
    if address == "auto":
        target = os.environ.get("RAY_ADDRESS", "")
        if not target and os.path.exists(RAY_CURRENT_CLUSTER):
            with open(RAY_CURRENT_CLUSTER, encoding="utf-8") as f:
                target = f.read().strip()
        if not target:
            raise _fix(address, "no Ray cluster was started on this machine (no RAY_ADDRESS, no "
                       f"{RAY_CURRENT_CLUSTER})")
    hostport = target.split("://", 1)[1] if "://" in target else target
    host, sep, port = hostport.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError(f"--address {address}: not a Ray address; give HOST:PORT (e.g. 127.0.0.1:6379, what "
                          "`ray start --head` prints), ray://HOST:PORT or auto")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=PROBE_TIMEOUT_S).close()
    except socket.gaierror:
        raise _fix(address, f"the host {host!r} is not known") from None
    except (ConnectionRefusedError, socket.timeout, OSError) as e:
        raise _fix(address, f"nothing is listening there ({type(e).__name__})") from None
