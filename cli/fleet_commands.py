"""`edgepose keys generate` and `edgepose provision`: CURVE keypairs and per-board bundles."""

import json
import os
import shutil
from typing import Optional

from .errors import CliError

# Where the first-boot unit looks for a bundle, in order (boot partition first).
DEFAULT_BUNDLE_PATHS = ["/boot/edgepose-bundle", "/var/lib/edgepose-bundle"]
# The i.MX 8M's unique id as Mendel's device tree exposes it.
SERIAL_PATH = "/sys/firmware/devicetree/base/serial-number"


def register(subparsers) -> None:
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
    check.set_defaults(func=_keys_check)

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


def _keys_generate(args) -> int:
    from edgepose.proto import keys

    try:
        public, secret = keys.generate_keypair(args.name, args.dir)
        key = keys.load_public_key(public).decode("ascii")
    except (keys.KeyFileError, OSError) as exc:
        raise CliError(str(exc)) from None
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
    print(f"{args.path}: ok, public key {public.decode('ascii')}")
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
        print(json.dumps({"bundles": bundles, "allowlist": os.path.join(args.out, "allowlist")}))
    else:
        for path in bundles:
            print(f"wrote bundle {path}")
        print(f"copy {os.path.join(args.out, 'allowlist')}/*.key into the backend's and fleet's allow-list "
              "folders")
    return 0


def _board_serial() -> Optional[str]:
    try:
        with open(SERIAL_PATH, "rb") as f:
            return f.read().strip(b"\0\n ").decode("ascii", "replace") or None
    except OSError:
        return None


def _apply(args, provision) -> int:
    candidates = args.apply
    bundle = provision.find_bundle(candidates)
    if bundle is None:
        print(f"no provisioning bundle in {', '.join(candidates)}: nothing to apply")
        return 0
    serial = _board_serial() if args.root == "/" else None
    manifest = provision.apply_bundle(bundle, root=args.root, board_serial=serial)
    if args.remove:
        shutil.rmtree(bundle)
    if args.json:
        print(json.dumps({"applied": bundle, "sensor_id": manifest["sensor_id"], "removed": args.remove}))
    else:
        print(f"applied bundle {bundle}: sensor {manifest['sensor_id']}, hostname {manifest['hostname']}")
    return 0
