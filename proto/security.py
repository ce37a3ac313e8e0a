"""ZeroMQ CURVE on every socket: one place that turns the `security` config section into socket options.

Servers (the backend's PULL/PUB sockets, the fleet's ROUTER) use `secure_server` and run one ZAP handler
per zmq context (`edgepose.auth`: the allow-lists, which are no part of the wire contract), so only
clients whose keys are allowed get in. Clients (the sensor's PUSH, SUB and DEALER) use `secure_client`
with the server's public key, so they talk only to that server.
`plain` mode (no CURVE) exists for a lab bench; it must be chosen explicitly in config and logs a warning
each time a process starts with it.
"""
import logging
import os
from typing import Any, Dict, NamedTuple, Optional

import zmq

from . import keys

log = logging.getLogger(__name__)

CURVE = "curve"
PLAIN = "plain"
KEYS_DIR = "/var/lib/edgepose/keys"   # where provisioning puts a board's keys (cli/provision.py)


class SocketSecurity(NamedTuple):
    """This process's identity on the wire: its CURVE keypair, or plain mode (no keys)."""

    mode: str
    public_key: Optional[bytes] = None
    secret_key: Optional[bytes] = None

    @property
    def curve(self) -> bool:
        return self.mode == CURVE


def load_security(mode: str, secret_key_path: Optional[str], what: str,
                  setting: str = "security.secret_key") -> SocketSecurity:
    """The keypair of `secret_key_path` (a 0600 NAME.key_secret file) in curve mode; nothing in plain mode.

    `what` names the process in messages ("sensor cam1", "backend", "fleet"), `setting` where the path comes
    from (a config key, or the option of a consumer that has no config of its own). Raises KeyFileError (with
    the fix) for a missing, damaged or readable secret key and ValueError for an unknown mode.
    """
    if mode == PLAIN:
        log.warning("%s: security.mode is plain: sockets are NOT encrypted or authenticated; anyone on the "
                    "network can read, inject and reconfigure. Use it only on a lab bench.", what)
        return SocketSecurity(PLAIN)
    if mode != CURVE:
        raise ValueError("%s: security.mode %r: expected curve or plain" % (what, mode))
    if not secret_key_path:
        raise keys.KeyFileError("%s: %s is not set: point it at this machine's NAME.key_secret (create one "
                                "with `edgepose keys generate NAME`)" % (what, setting))
    public, secret = keys.load_secret_key(secret_key_path)
    return SocketSecurity(CURVE, public, secret)


def server_public_key(security: SocketSecurity, path: Optional[str], what: str) -> Optional[bytes]:
    """The public key of the server a client talks to (None in plain mode)."""
    if not security.curve:
        return None
    if not path:
        raise keys.KeyFileError("%s is not set: point it at the server's NAME.key file (from provisioning "
                                "or `edgepose keys generate`)" % what)
    return keys.load_public_key(path)


def secure_server(socket: zmq.Socket, security: SocketSecurity, domain: str = "*") -> None:
    """Make `socket` (before bind) a CURVE server; its clients are checked by the context's Authenticator
    against the allow-list of `domain`."""
    if security.curve:
        socket.setsockopt(zmq.CURVE_SECRETKEY, security.secret_key)
        socket.setsockopt(zmq.CURVE_PUBLICKEY, security.public_key)
        socket.setsockopt(zmq.CURVE_SERVER, 1)
        socket.setsockopt(zmq.ZAP_DOMAIN, domain.encode("ascii"))


def secure_client(socket: zmq.Socket, security: SocketSecurity, server_key: Optional[bytes]) -> None:
    """Make `socket` (before connect) a CURVE client that accepts only the server holding `server_key`."""
    if security.curve:
        if server_key is None:
            raise ValueError("a CURVE client needs the server's public key")
        socket.setsockopt(zmq.CURVE_SECRETKEY, security.secret_key)
        socket.setsockopt(zmq.CURVE_PUBLICKEY, security.public_key)
        socket.setsockopt(zmq.CURVE_SERVERKEY, server_key)


def sensor_security(config: Dict[str, Any]) -> SocketSecurity:
    """The sensor's keypair from an effective sensor config (default path: KEYS_DIR/<sensor id>.key_secret)."""
    section = config["security"]
    sensor_id = config["sensor"]["id"]
    path = section["secret_key"] or os.path.join(KEYS_DIR, sensor_id + keys.SECRET_SUFFIX)
    return load_security(section["mode"], path, "sensor %s" % sensor_id)


def backend_security(config: Dict[str, Any], what: str = "backend") -> SocketSecurity:
    """The backend's keypair from an effective backend config."""
    section = config["security"]
    return load_security(section["mode"], section["secret_key"], what)
