"""The operators' side of the fleet: where they connect, how a request is checked before the server acts on it,
and the client that sends one (`edgepose fleet push / status / rollback`)."""
import itertools
import json
import os
import re
from typing import Any, Dict, Optional

import zmq
from edgepose.proto import security
from edgepose.proto.topics import ADMIN_ENDPOINT

PLAIN_ADMIN_SOCKET = "admin.sock"   # in the state folder: plain mode's admin socket, reachable by its owner only
# Admin requests are flat JSON objects; deeper nesting is refused before parsing (json recurses per level).
MAX_REQUEST_DEPTH = 8
_JSON_STRING = re.compile(r'"(?:[^"\\]|\\.)*"')
_JSON_BRACKET = re.compile(r"[\[\]{}]")


class FleetError(ValueError):
    """A push or rollback that cannot be done; the message says why and what to do."""


def operator_endpoint(endpoint: str, state_dir: str, plain: bool) -> str:
    """The operators' endpoint: as given in curve mode (CURVE with the admins' allow-list authenticates);
    in plain mode, where nothing authenticates a TCP client, the default becomes the owner-only
    `ipc://STATE/admin.sock` and any other TCP endpoint is refused."""
    if not plain or endpoint.startswith("ipc://"):
        return endpoint
    if endpoint == ADMIN_ENDPOINT:
        return "ipc://" + os.path.join(os.path.abspath(state_dir), PLAIN_ADMIN_SOCKET)
    raise FleetError("admin endpoint %r: in plain mode nothing authenticates operators over TCP; use "
                     "ipc://PATH (a socket file only its owner may open) or leave the default" % endpoint)


def json_depth(text: str) -> int:
    """How deeply arrays and objects nest in JSON `text` (brackets inside strings do not count)."""
    brackets = _JSON_BRACKET.findall(_JSON_STRING.sub("", text))
    return max(itertools.accumulate(1 if b in "[{" else -1 for b in brackets), default=0)


def parse_request(data: bytes) -> Dict[str, Any]:
    """An operator request: a JSON object nested at most MAX_REQUEST_DEPTH deep; FleetError names the fault."""
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise FleetError("a request is UTF-8 JSON: %s" % exc)
    depth = json_depth(text)
    if depth > MAX_REQUEST_DEPTH:
        raise FleetError("a request nests %d deep, more than the %d allowed: send a flat JSON object such as "
                         '{"cmd": "status"}' % (depth, MAX_REQUEST_DEPTH))
    try:
        request = json.loads(text)
    except ValueError as exc:
        raise FleetError("a request is JSON: %s" % exc)
    if not isinstance(request, dict):
        raise FleetError("a request is a JSON object, got %s" % type(request).__name__)
    return request


def require(value: Any, kind: type, what: str) -> None:
    """FleetError unless `value` is a `kind`: a request's field checked before the server uses it."""
    if not isinstance(value, kind):
        raise FleetError("%s: expected %s, got %s %.40r" % (what, kind.__name__, type(value).__name__, value))


def request(endpoint: str, message: Dict[str, Any], socket_security: security.SocketSecurity,
            fleet_key: Optional[bytes], timeout_s: float = 5.0) -> Dict[str, Any]:
    """One operator request to a serving fleet (REQ over CURVE); the reply, or FleetError with the reason."""
    context = zmq.Context()
    sock = context.socket(zmq.REQ)
    try:
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.MAXMSGSIZE, 16 * 1024 * 1024)
        security.secure_client(sock, socket_security, fleet_key)
        try:
            sock.connect(endpoint)
        except zmq.ZMQError as exc:   # a host ZeroMQ cannot take (tcp://no such host:5561)
            raise FleetError("admin endpoint %s: cannot connect (%s); check --admin-endpoint" % (endpoint, exc)) from None
        sock.send(json.dumps(message).encode("utf-8"))
        if not sock.poll(int(timeout_s * 1000)):
            raise FleetError("no answer from the fleet at %s within %g s: is `edgepose fleet serve` running, and "
                             "is this key in its admins folder?" % (endpoint, timeout_s))
        reply = json.loads(sock.recv().decode("utf-8"))
    finally:
        sock.close(0)
        context.term()
    if not reply.get("ok"):
        raise FleetError(reply.get("error", "the fleet refused the request"))
    return reply
