"""`edgepose view`: a live Foxglove view of a running backend (skeletons, camera frusta, feedback, sensors)."""
import json
import signal
import sys


def register(subparsers) -> None:
    view = subparsers.add_parser(
        "view", help="live 3D view in Foxglove (WebSocket) of a running backend",
        description="Subscribe to a backend's Skeletons3D and Feedback2D and serve them on a Foxglove WebSocket: "
                    "open ws://HOST:PORT in Foxglove (layout: docs/foxglove-layout.json).")
    view.add_argument("--config", required=True, help="the backend's YAML config (calibration, endpoints, security)")
    view.add_argument("--connect", default="127.0.0.1",
                      help="backend host, for endpoints bound to * (default 127.0.0.1)")
    view.add_argument("--host", default="127.0.0.1", help="WebSocket address to listen on (default 127.0.0.1)")
    view.add_argument("--port", type=int, default=8765, help="WebSocket port (default 8765; 0 picks a free one)")
    view.add_argument("--secret-key", help="this consumer's NAME.key_secret (curve mode; its NAME.key must be in "
                      "the backend's allow-list)")
    view.add_argument("--server-key", help="the backend's public NAME.key (curve mode)")
    view.add_argument("--json", action="store_true", help="print the message counts as JSON when stopped")
    view.set_defaults(func=view_command)


def connect_endpoint(bound: str, host: str) -> str:
    """The address a client connects to for a bind endpoint: `tcp://*:5557` -> `tcp://HOST:5557`."""
    scheme, _, rest = bound.partition("://")
    if scheme != "tcp":
        return bound
    address, _, port = rest.rpartition(":")
    return "tcp://%s:%s" % (host if address in ("*", "0.0.0.0", "") else address, port)


def view_command(args) -> int:
    from edgepose.proto import keys, security
    from edgepose.proto.calibration import CalibrationError, load_calibration
    from edgepose.proto.config import ConfigError, load_backend_config

    from .errors import CliError
    if not 0 <= args.port <= 65535:
        raise CliError("--port must be 0 to 65535, got %d" % args.port)
    try:
        config = load_backend_config(args.config)
        cameras = load_calibration(config["calibration"])
        mode = config["security"]["mode"]
        socket_security = security.load_security(mode, args.secret_key, "view")
        server_key = security.server_public_key(socket_security, args.server_key, "--server-key")
    except (ConfigError, CalibrationError, keys.KeyFileError, ValueError) as error:
        raise CliError(str(error))
    try:
        from edgepose.backend.live_view import run_view
    except ImportError as error:
        raise CliError("the live view needs foxglove-sdk (pip install 'edgepose[backend]'): %s" % error)
    stopping = []
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stopping.append(True))
    endpoints = config["endpoints"]
    counts = run_view(cameras, connect_endpoint(endpoints["skeletons"], args.connect),
                      connect_endpoint(endpoints["feedback"], args.connect), socket_security=socket_security,
                      server_key=server_key, host=args.host, port=args.port, stop=lambda: bool(stopping),
                      ready=lambda port: print("view: ws://%s:%d" % (args.host, port), file=sys.stderr, flush=True))
    if args.json:
        print(json.dumps(counts))
    return 0
