"""Socket topics and default endpoints that sensors, backend, fleet and consumers agree on."""
import re

# Backend binds these; sensors and consumers connect to the backend host on the same ports.
FRAMES_ENDPOINT = "tcp://*:5555"       # PULL: Frame2D from all sensors
FEEDBACK_ENDPOINT = "tcp://*:5556"     # PUB: Feedback2D, one topic per sensor
SKELETONS_ENDPOINT = "tcp://*:5557"    # PUB: Skeletons3D for consumers
FLEET_ENDPOINT = "tcp://*:5560"        # ROUTER: remote configuration
ADMIN_ENDPOINT = "tcp://127.0.0.1:5561"  # REP: the fleet's operators (push, status, rollback), loopback

# In plain mode (no CURVE: anyone who reaches a port may talk to it) a default endpoint above binds loopback
# only; to serve other hosts in plain mode, name the address (tcp://0.0.0.0:5555 listens on every interface).
LOOPBACK = "127.0.0.1"
# A host an endpoint tcp://HOST:PORT can name: a DNS name or an IPv4 / IPv6 address.
_HOST = re.compile(r"^[A-Za-z0-9]([A-Za-z0-9.-]{0,251}[A-Za-z0-9])?$|^\[?[0-9A-Fa-f:.]+\]?$")

SKELETONS_TOPIC = b"skeletons3d"
RECEIPTS_TOPIC = b"receipts"           # on the skeletons socket: BackendReceipts, for the fleet (a consumer)

# Fleet messages are two frames [kind, serialised protobuf]: sensor -> fleet HELLO (SensorHello), STATUS
# (SensorStatus), ACK (ConfigAck); fleet -> sensor OFFER (ConfigOffer).
FLEET_HELLO, FLEET_STATUS, FLEET_ACK, FLEET_OFFER = b"hello", b"status", b"ack", b"offer"
FLEET_RECEIPT = b"receipt"             # fleet -> sensor: SensorReceipt, the backend's receipt of its frames

# Receiving sockets refuse larger messages (zmq.MAXMSGSIZE), so a hostile length cannot make them allocate.
MAX_MESSAGE_BYTES = 1 << 20
# CURVE wraps each message in a MESSAGE command (name, nonce, MAC: about 20 bytes more on the wire) and the
# receiver's MAXMSGSIZE counts the wrapped size, so a sender keeps its payloads this much below the limit.
CURVE_OVERHEAD_BYTES = 64
MAX_PAYLOAD_BYTES = MAX_MESSAGE_BYTES - CURVE_OVERHEAD_BYTES


def is_host(value: object) -> bool:
    """Whether `value` is a host name or IP address (e.g. 10.0.0.2, backend.lan), as a connect endpoint needs."""
    return isinstance(value, str) and bool(_HOST.match(value))


def bind_endpoint(endpoint: str, plain: bool) -> str:
    """The endpoint to bind: in plain mode a wildcard default `tcp://*:PORT` becomes `tcp://127.0.0.1:PORT`;
    anything else (an explicit address, CURVE mode) as given."""
    if plain and endpoint.startswith("tcp://*:"):
        return "tcp://" + LOOPBACK + endpoint[len("tcp://*"):]
    return endpoint


def feedback_topic(sensor_id: str) -> bytes:
    """Topic of one sensor's feedback. The NUL terminator keeps "cam1" from also matching "cam10"."""
    return b"fb/" + sensor_id.encode("utf-8") + b"\0"
