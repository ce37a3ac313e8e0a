"""`edgepose view`: a live Foxglove view of a running backend (skeletons, camera frusta, feedback, sensors)."""
import json
import signal
import sys
import time


def register(subparsers) -> None:
    view = subparsers.add_parser(
        "view", help="live 3D view in Foxglove (WebSocket) of a running backend",
        description="Subscribe to a backend's Skeletons3D and Feedback2D and serve them on a Foxglove WebSocket: "
                    "open ws://HOST:PORT in Foxglove (layout: docs/foxglove-layout.json).")
    _subscriber_options(view)
    view.add_argument("--host", default="127.0.0.1", help="WebSocket address to listen on (default 127.0.0.1)")
    view.add_argument("--port", type=int, default=8765, help="WebSocket port (default 8765; 0 picks a free one)")
    view.add_argument("--record", metavar="FILE", help="also write what is shown to this MCAP file")
    view.set_defaults(func=view_command)

    record = subparsers.add_parser(
        "record", help="record a running backend's skeletons and feedback to MCAP (Foxglove opens it)",
        description="Subscribe to a backend as `edgepose view` does and write the scene to an MCAP file until "
                    "stopped (SIGINT/SIGTERM) or --seconds. For a recording that `edgepose replay --mcap` can run "
                    "again (with every Frame2D), set `output.mcap` in the backend's config.")
    _subscriber_options(record)
    record.add_argument("--out", required=True, help="the MCAP file to write")
    record.add_argument("--seconds", type=float, default=0.0, help="stop after this long (default: when stopped)")
    record.set_defaults(func=record_command)


def _subscriber_options(parser) -> None:
    """What a consumer of the backend needs: its config, host and keys."""
    parser.add_argument("--config", required=True, help="the backend's YAML config (calibration, endpoints, security)")
    parser.add_argument("--connect", default="127.0.0.1", help="backend host, for endpoints bound to * (default 127.0.0.1)")
    parser.add_argument("--secret-key", help="this consumer's NAME.key_secret (curve mode; its NAME.key must be in the "
                        "backend's allow-list)")
    parser.add_argument("--server-key", help="the backend's public NAME.key (curve mode)")
    parser.add_argument("--json", action="store_true", help="print the message counts as JSON when stopped")


def connect_endpoint(bound: str, host: str) -> str:
    """The address a client connects to for a bind endpoint: `tcp://*:5557` -> `tcp://HOST:5557`."""
    scheme, _, rest = bound.partition("://")
    if scheme != "tcp":
        return bound
    address, _, port = rest.rpartition(":")
    return "tcp://%s:%s" % (host if address in ("*", "0.0.0.0", "") else address, port)


def record_command(args) -> int:
    from .errors import CliError
    if not args.seconds >= 0:   # NaN too: it never ran out
        raise CliError("--seconds must be >= 0, got %g" % args.seconds)
    args.host, args.port, args.record = None, None, args.out
    return view_command(args)


def view_command(args) -> int:
    from edgepose.proto import keys, security
    from edgepose.proto.calibration import CalibrationError, load_calibration
    from edgepose.proto.config import ConfigError, load_backend_config
    from edgepose.proto.topics import is_host

    from .errors import CliError
    if args.port is not None and not 0 <= args.port <= 65535:
        raise CliError("--port must be 0 to 65535, got %d" % args.port)
    if not is_host(args.connect):
        raise CliError("--connect %r: give the backend's host name or IP address (e.g. 10.0.0.2)" % args.connect)
    try:
        config = load_backend_config(args.config)
        cameras = load_calibration(config["calibration"])
        mode = config["security"]["mode"]
        socket_security = security.load_security(mode, args.secret_key, args.command, "--secret-key")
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
    seconds = getattr(args, "seconds", 0.0)
    until = time.monotonic() + seconds if seconds > 0 else float("inf")

    def ready(port) -> None:
        where = "ws://%s:%d" % (args.host, port) if port is not None else "recording to %s" % args.record
        print("%s: %s" % (args.command, where), file=sys.stderr, flush=True)

    endpoints = config["endpoints"]
    try:
        counts = run_view(cameras, connect_endpoint(endpoints["skeletons"], args.connect),
                          connect_endpoint(endpoints["feedback"], args.connect), socket_security=socket_security,
                          server_key=server_key, host=args.host, port=args.port, record=args.record,
                          stop=lambda: bool(stopping) or time.monotonic() > until, ready=ready)
    except ValueError as error:
        raise CliError(str(error))
    if args.json:
        print(json.dumps(counts))
    return 0
