"""`edgepose keys generate` and `edgepose provision`: CURVE keypairs and per-board bundles."""

import json
import os
import time
from typing import Optional

from edgepose.proto.topics import ADMIN_ENDPOINT, FLEET_ENDPOINT

from .core_commands import endpoint_argument, positive
from .errors import CliError

# The i.MX 8M's unique id as Mendel's device tree exposes it.
SERIAL_PATH = "/sys/firmware/devicetree/base/serial-number"
FLEET_STATE = "/var/lib/edgepose-fleet"  # edgepose-fleet.service's StateDirectory


def register(subparsers) -> None:
    _register_fleet(subparsers)
    keys_parser = subparsers.add_parser("keys", help="CURVE keypairs for sensors, backend and fleet")
    keys_sub = keys_parser.add_subparsers(dest="keys_command", metavar="KEYS_COMMAND")
    keys_sub.required = True
    gen = keys_sub.add_parser("generate", help="write NAME.key (public, 0644) and NAME.key_secret (0600)")
    gen.add_argument("name", help="key name: a sensor id, 'backend' or 'fleet'")
    gen.add_argument("--dir", default=".", help="folder to write into (default: the current folder)")
    gen.add_argument("--json", action="store_true", help="print the paths and public key as JSON")
    gen.set_defaults(func=_keys_generate)

    check = keys_sub.add_parser("check", help="load a key file; refuse a secret key others can read")
    check.add_argument("path", help="NAME.key_secret or NAME.key")
    check.add_argument("--json", action="store_true", help="print the result as JSON")
    check.set_defaults(func=_keys_check)

    allow = keys_sub.add_parser("allow", help="file a public key under a role and identity in an allow-list",
                                description="Writes DIR/ROLE/NAME.key: the key then speaks as NAME in ROLE only "
                                            "(sensors: frames and feedback of sensor NAME; consumers: skeletons and "
                                            "all feedback; admins: fleet operators). Running servers pick it up.")
    allow.add_argument("role", help="sensors, consumers or admins")
    allow.add_argument("name", help="the identity: the sensor id for a sensor")
    allow.add_argument("public_key", help="the client's NAME.key file")
    allow.add_argument("--dir", required=True, help="the allow-list folder (the backend's security.allowed_keys_dir)")
    allow.set_defaults(func=_keys_allow)
    revoke = keys_sub.add_parser("revoke", help="remove a key from an allow-list (running servers cut it off)")
    revoke.add_argument("role", help="sensors, consumers or admins")
    revoke.add_argument("name", help="the identity it was filed as")
    revoke.add_argument("--dir", required=True, help="the allow-list folder")
    revoke.set_defaults(func=_keys_revoke)
    migrate = keys_sub.add_parser("migrate", help="move an allow-list of before roles into role folders: sensors/ "
                                                  "and consumers/ (the backend), sensors/ and admins/ (the fleet)")
    migrate.add_argument("dir", help="the allow-list folder that holds NAME.key files directly")
    migrate.add_argument("--consumer", action="append", default=[], metavar="NAME",
                         help="a key that is a consumer's (view, record), not a sensor's; repeat for each")
    migrate.add_argument("--admins", metavar="OLD_DIR",
                         help="the fleet's operators' folder of before (STATE/admins): its keys move to DIR/admins/")
    migrate.set_defaults(func=_keys_migrate)

    prov = subparsers.add_parser(
        "provision", help="per-board bundles from an inventory, or apply one at first boot",
        description="With --inventory/--out: write one bundle per board (config, CURVE keys, camera "
                    "intrinsics, time server). With --apply: install the first bundle found (first boot).")
    prov.add_argument("--inventory", help="inventory YAML of the boards (see images/DEPLOY.md)")
    prov.add_argument("--out", help="folder for the bundles (one sub-folder per sensor id)")
    prov.add_argument("--apply", action="append", metavar="BUNDLE",
                      help="a bundle folder to apply; repeat to try several in order")
    prov.add_argument("--root", default="/", help="system root to apply into (default /)")
    prov.add_argument("--remove", action="store_true",
                      help="delete the bundle after applying it (the secret key must not stay behind)")
    prov.add_argument("--json", action="store_true", help="machine-readable output")
    prov.set_defaults(func=_provision)


def _register_fleet(subparsers) -> None:
    fleet = subparsers.add_parser("fleet", help="remote configuration of the sensors (serve, push, status, rollback)")
    sub = fleet.add_subparsers(dest="fleet_command", metavar="FLEET_COMMAND")
    sub.required = True
    serve = sub.add_parser("serve", help="the fleet endpoint the sensors' config agents connect to")
    serve.add_argument("--endpoint", default=FLEET_ENDPOINT, type=endpoint_argument("--endpoint"),
                       help="ROUTER for the sensors (default %s; with --plain loopback unless an address is named)"
                       % FLEET_ENDPOINT)
    serve.add_argument("--key", help="the fleet's secret key (default STATE/keys/fleet.key_secret)")
    serve.add_argument("--allowed-keys", help="the allow-list: sensors/ID.key and admins/NAME.key (default STATE/allowed)")
    serve.add_argument("--resend-s", type=positive(float, "--resend-s"), default=10.0,
                       help="re-offer an unacked config after this")
    serve.add_argument("--config", help="the fleet's config (backend: endpoint, public_key; see docs/fleet.md); "
                                        "default: the backend on this host, tcp://127.0.0.1:5557")
    serve.add_argument("--backend", metavar="ENDPOINT", action="append",
                       help="override backend.endpoint: the backend's skeletons endpoint (tcp://HOST:5557), whose "
                            "receipts judge each new config's sender health and give `status` its rx fps (the "
                            "fleet's key must be in the backend's allowed_keys_dir/consumers/); once per backend "
                            "with zones (a border sensor's config is healthy when the backend of each of its sender "
                            "endpoints confirms); 'none': no receipts")
    serve.add_argument("--backend-key", help="override backend.public_key (default STATE/keys/backend.key)")
    serve.set_defaults(func=_fleet_serve)
    push = sub.add_parser("push", help="validate a sensor config and make it the desired one")
    target = push.add_mutually_exclusive_group(required=True)
    target.add_argument("--sensor", help="the sensor id")
    target.add_argument("--all", action="store_true", help="every sensor, also those that connect later")
    push.add_argument("file", help="sensor config YAML (version: optional, bumped when left out)")
    push.set_defaults(func=_fleet_push)
    status = sub.add_parser("status", help="sensors, online, config version, last ack, fps, drops, temperatures")
    status.set_defaults(func=_fleet_status)
    rollback = sub.add_parser("rollback", help="offer the previously applied config again, as a new version")
    rollback.add_argument("--sensor", required=True, help="the sensor id")
    rollback.set_defaults(func=_fleet_rollback)
    for parser in (serve, push, status, rollback):
        parser.add_argument("--state", default=FLEET_STATE, help="the fleet's state folder (default %s)" % FLEET_STATE)
        parser.add_argument("--admin-endpoint", default=ADMIN_ENDPOINT, type=endpoint_argument("--admin-endpoint"),
                            help="the operators' REP socket (default " + ADMIN_ENDPOINT + "; with --plain "
                                 "ipc://STATE/admin.sock, owner-only: plain mode never takes operators over TCP)")
        parser.add_argument("--plain", action="store_true", help="no CURVE (lab bench only; logs a warning)")
    for parser in (push, status, rollback):
        parser.add_argument("--key", help="the operator's secret key (default STATE/keys/admin.key_secret)")
        parser.add_argument("--fleet-key", help="the fleet's public key (default STATE/keys/fleet.key)")
        parser.add_argument("--timeout", type=positive(float, "--timeout"), default=5.0,
                            help="seconds to wait for the fleet")
        parser.add_argument("--json", action="store_true", help="machine-readable output")


def _security(args, name: str):
    from edgepose.proto import keys, security

    try:
        return security.load_security(security.PLAIN if args.plain else security.CURVE,
                                      args.key or os.path.join(args.state, "keys", name + keys.SECRET_SUFFIX),
                                      "fleet" if name == "fleet" else "fleet operator")
    except keys.KeyFileError as exc:
        raise CliError(str(exc)) from None


def _fleet_serve(args) -> int:
    import signal

    from edgepose.fleet import server as fleet
    from edgepose.fleet.config import backend_endpoints, load_fleet_config, override_endpoints
    from edgepose.proto import keys

    socket_security = _security(args, "fleet")
    try:
        backend = load_fleet_config(args.config, args.state)["backend"]
        if args.backend:
            backend["endpoint"] = override_endpoints(args.backend)
        backend_key = _backend_key(socket_security, backend, args.backend_key)
        server = fleet.FleetServer(args.state, args.endpoint, args.admin_endpoint, socket_security,
                                   allowed_dir=args.allowed_keys, resend_s=args.resend_s,
                                   backend_endpoints=backend_endpoints(backend), backend_key=backend_key,
                                   receipts_timeout_s=backend["receipts_timeout_s"])
    except (keys.KeyFileError, ValueError) as exc:
        raise CliError(str(exc)) from None
    except OSError as exc:   # the state folder, made and written by the server
        raise CliError("--state %s: cannot keep the fleet's state there (%s: %s); pick a writable folder"
                       % (args.state, exc.strerror, exc.filename)) from None
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: server.stop.set())
    try:
        server.run()
    finally:
        server.close()
    return 0


def _backend_key(socket_security, backend, override):
    """The backend's public key for its receipts (None without a backend, or in plain mode)."""
    from edgepose.proto import keys, security

    if backend["endpoint"] is None:
        return None
    path = override or backend["public_key"]
    try:
        return security.server_public_key(socket_security, path, "backend.public_key")
    except keys.KeyFileError as exc:
        raise CliError("%s. The fleet judges each new config's sender health by the receipts of the backend at %s: "
                       "put that backend's backend.key at %s (or set backend.public_key in the fleet's config), or "
                       "run without receipts (backend.endpoint: null, or --backend none)"
                       % (exc, backend["endpoint"], path)) from None


def _fleet_request(args, message):
    from edgepose.fleet import requests as fleet
    from edgepose.proto import keys, security

    socket_security = _security(args, "admin")
    try:
        fleet_key = security.server_public_key(
            socket_security, args.fleet_key or os.path.join(args.state, "keys", "fleet" + keys.PUBLIC_SUFFIX),
            "--fleet-key")
        endpoint = args.admin_endpoint
        if not socket_security.curve and endpoint == ADMIN_ENDPOINT:  # where a plain fleet serves operators
            endpoint = fleet.operator_endpoint(endpoint, args.state, plain=True)
        return fleet.request(endpoint, message, socket_security, fleet_key, args.timeout)
    except (keys.KeyFileError, fleet.FleetError) as exc:
        raise CliError(str(exc)) from None


def _fleet_push(args) -> int:
    from edgepose.proto.config import ConfigError, load_sensor_config

    try:
        load_sensor_config(args.file)
    except ConfigError as exc:
        raise CliError(str(exc)) from None
    with open(args.file, "rb") as handle:
        text = handle.read().decode("utf-8")
    reply = _fleet_request(args, {"cmd": "push", "yaml_text": text, "sensor": args.sensor, "to_all": args.all})
    if args.json:
        print(json.dumps(reply))
    else:
        print("desired config version %d for %s" % (reply["version"], ", ".join(reply["sensors"]) or "(no sensor yet)"))
    return 0


def _fleet_rollback(args) -> int:
    reply = _fleet_request(args, {"cmd": "rollback", "sensor": args.sensor})
    if args.json:
        print(json.dumps(reply))
    else:
        print("sensor %s: offering version %d (the config of version %d)"
              % (args.sensor, reply["version"], reply["rolled_back_to"]))
    return 0


def _fleet_status(args) -> int:
    reply = _fleet_request(args, {"cmd": "status"})
    if args.json:
        print(json.dumps(reply["sensors"]))
        return 0
    header = ("sensor", "online", "version", "desired", "last ack", "fps", "rx fps", "drops", "temp C", "uptime s",
              "first boot")
    backend = reply.get("backend")
    if backend:
        print("sender health: %s" % {"receipts": "by the receipts of the backend at %s" % backend["endpoint"],
                                     "silent": "backend at %s SILENT" % backend["endpoint"],
                                     "off": "by the sensors' own sockets"}.get(backend["state"], backend["state"])
              + " (%s)" % backend["detail"])
    rows = [header]
    for row in reply["sensors"]:
        ack = row["last_ack"]
        ack_text = "-" if ack is None else "v%d %s%s" % (ack["version"], ack["result"],
                                                          ": " + ack["error"] if ack["error"] else "")
        temps = " ".join("%s=%.0f" % item for item in sorted(row["temperatures_c"].items())) or "-"
        rows.append((row["sensor"], "yes" if row["online"] else "no", _show(row["version"]),
                     _show(row["desired_version"]), ack_text, _show(row["fps"]), _show(row.get("received_fps")),
                     _show(row["drops"]), temps,
                     _show(None if row["uptime_s"] is None else round(row["uptime_s"])),
                     _first_boot(row.get("provisioning"))))
    widths = [max(len(r[i]) for r in rows) for i in range(len(header) - 1)]
    for r in rows:
        print("  ".join(cell.ljust(width) for cell, width in zip(r, widths)) + "  " + r[-1])
    return 0


def _first_boot(status) -> str:
    """The first-boot column: "-" (not reported), the state, or the failed step with when, why and the fix."""
    if not status:
        return "-"
    when = ""
    if status.get("updated_ns"):
        when = " " + time.strftime("%Y-%m-%d %H:%M:%SZ", time.gmtime(status["updated_ns"] / 1e9))
    if status.get("state") == "failed":
        return "failed at %s%s: %s (fix: %s)" % (status.get("step"), when, status.get("error"), status.get("fix"))
    return "%s%s" % (status.get("state") or "?", " at " + status["step"] if status.get("state") == "running" else "")


def _show(value) -> str:
    if value is None:
        return "-"
    return "%.1f" % value if isinstance(value, float) else str(value)


def _keys_generate(args) -> int:
    from edgepose.proto import keys

    try:
        public, secret = keys.generate_keypair(args.name, args.dir)
        key = keys.load_public_key(public).decode("ascii")
    except keys.KeyFileError as exc:
        raise CliError(str(exc)) from None
    except OSError as exc:
        raise CliError(f"--dir {args.dir}: cannot write the keys there ({exc.strerror}); pick a writable folder") from None
    if args.json:
        print(json.dumps({"public": public, "secret": secret, "public_key": key}))
    else:
        print(f"wrote {public} (public, 0644) and {secret} (secret, 0600)")
    return 0


def _keys_check(args) -> int:
    from edgepose.proto import keys

    try:
        if args.path.endswith(keys.SECRET_SUFFIX):
            public = keys.load_secret_key(args.path)[0]
        else:
            public = keys.load_public_key(args.path)
    except keys.KeyFileError as exc:
        raise CliError(str(exc)) from None
    if args.json:
        print(json.dumps({"path": args.path, "ok": True, "public_key": public.decode("ascii"),
                          "secret": args.path.endswith(keys.SECRET_SUFFIX)}))
    else:
        print(f"{args.path}: ok, public key {public.decode('ascii')}")
    return 0


def _keys_allow(args) -> int:
    from edgepose.proto.keys import KeyFileError

    from . import provision

    try:
        path = provision.allow_key(args.dir, args.role, args.name, args.public_key)
    except (provision.ProvisionError, KeyFileError, OSError) as exc:
        raise CliError(str(exc)) from None
    print(f"wrote {path}: the key speaks as {args.name} in role {args.role}")
    return 0


def _keys_revoke(args) -> int:
    from . import provision

    try:
        path = provision.revoke_key(args.dir, args.role, args.name)
    except (provision.ProvisionError, OSError) as exc:
        raise CliError(str(exc)) from None
    print(f"removed {path}: running servers refuse it from their next re-read (security.allowed_keys_reload_s)")
    return 0


def _keys_migrate(args) -> int:
    from . import provision

    try:
        moved = provision.migrate_allow_list(args.dir, args.consumer, args.admins)
    except (provision.ProvisionError, OSError) as exc:
        raise CliError(str(exc)) from None
    for role, names in moved.items():
        print(f"{role}: {', '.join(names) or '-'}")
    return 0


def _provision(args) -> int:
    from edgepose.proto.keys import KeyFileError

    from . import provision

    try:
        if args.apply:
            if args.inventory or args.out:
                raise CliError("give either --apply BUNDLE or --inventory FILE --out DIR, not both")
            return _apply(args, provision)
        if not (args.inventory and args.out):
            raise CliError("provision needs --inventory FILE and --out DIR (or --apply BUNDLE at first boot)")
        inventory = provision.load_inventory(args.inventory)
        bundles = provision.write_bundles(inventory, args.out)
    except (provision.ProvisionError, KeyFileError) as exc:
        raise CliError(str(exc)) from None
    if args.json:
        print(json.dumps({"bundles": bundles, "allowlist": os.path.join(args.out, "allowlist", "sensors"),
                          "fleet": os.path.join(args.out, "fleet")}))
    else:
        for path in bundles:
            print(f"wrote bundle {path}")
        print(f"copy {os.path.join(args.out, 'allowlist', 'sensors')}/*.key into the backend's "
              "allowed_keys_dir/sensors/ and the fleet's STATE/allowed/sensors/ (each key speaks for its file's sensor id)")
        print(f"on the fleet host: {os.path.join(args.out, 'fleet', 'fleet.yaml')} is /etc/edgepose/fleet.yaml and "
              f"{os.path.join(args.out, 'fleet', 'backend.key')} goes into STATE/keys/ (the backend's receipts)")
    return 0


def _board_serial() -> Optional[str]:
    try:
        with open(SERIAL_PATH, "rb") as f:
            return f.read().strip(b"\0\n ").decode("ascii", "replace") or None
    except OSError:
        return None


def _apply(args, provision) -> int:
    candidates = args.apply
    serial = _board_serial() if args.root == "/" else None
    # An ApplyError (a ProvisionError) reaches the journal as a CliError naming the step and the fix.
    manifest = provision.apply_first(candidates, root=args.root, board_serial=serial, remove=args.remove)
    if manifest is None:
        print(f"no provisioning bundle in {', '.join(candidates)}: nothing to apply")
        return 0
    if args.json:
        print(json.dumps({"sensor_id": manifest["sensor_id"], "hostname": manifest["hostname"],
                          "removed": args.remove}))
    else:
        print(f"applied bundle for sensor {manifest['sensor_id']}, hostname {manifest['hostname']}")
    return 0
