"""The fleet's own config (`fleet serve --config`, `/etc/edgepose/fleet.yaml`): where the backend's receipts
come from. They are how a new config's sender health is judged (the sensor's own socket cannot tell a dead or
foreign endpoint that takes frames from the backend), so they are on by default: with no file the fleet reads
the backend on its own host. `endpoint: null` turns them off on purpose; `fleet status` then says the
sensors judge themselves. `edgepose provision` writes this file with the inventory's backend host.

    backend:
      endpoint: tcp://10.0.0.2:5557        # the backend's skeletons socket (it publishes the receipts there);
                                           # a list with zones: [tcp://zone-a:5557, tcp://zone-b:5557]
      public_key: /var/lib/edgepose-fleet/keys/backend.key   # default STATE/keys/backend.key
      receipts_timeout_s: 5.0              # no receipt for this long: `fleet status` says the backend is silent
"""
import os
import re
from typing import Any, Dict, List, Optional, Sequence

import yaml
from edgepose.proto import yaml_text
from edgepose.proto.config_schema import endpoint as endpoint_problem
from edgepose.proto.topics import LOOPBACK, SKELETONS_ENDPOINT

# The backend usually runs on the fleet's host: its skeletons port on loopback.
DEFAULT_BACKEND_ENDPOINT = SKELETONS_ENDPOINT.replace("*", LOOPBACK, 1)
DEFAULTS = {"backend": {"endpoint": DEFAULT_BACKEND_ENDPOINT, "public_key": None, "receipts_timeout_s": 5.0}}
_ENDPOINT = re.compile(r"^(tcp://[^\s/]+:\d+|ipc://\S+)$")


class FleetConfigError(ValueError):
    """The fleet's config is invalid; the message names the file, the key, the value and the fix."""


def load_fleet_config(path: Optional[str], state_dir: str) -> Dict[str, Any]:
    """The fleet config of `path` (None: the defaults) with `backend.public_key` resolved: relative to the file's
    folder, or STATE/keys/backend.key when left out."""
    doc: Any = {}
    where = path or "the fleet's defaults"
    if path is not None:
        try:
            with open(path, "rb") as handle:
                doc = yaml_text.load(handle.read().decode("utf-8"))
        except OSError as exc:
            raise FleetConfigError("fleet config %s: cannot read it (%s); write one (configs/fleet.example.yaml, "
                                   "or the fleet.yaml `edgepose provision` writes) or leave --config out"
                                   % (path, exc.strerror or exc))
        except (yaml.YAMLError, yaml_text.YamlLimitError, UnicodeDecodeError) as exc:
            raise FleetConfigError("fleet config %s: not valid YAML%s" % (path, yaml_text.error_text(exc)))
    doc = {} if doc is None else doc
    _mapping(where, "the file", doc, DEFAULTS)
    backend = dict(DEFAULTS["backend"], **_mapping(where, "backend", doc.get("backend", {}), DEFAULTS["backend"]))
    endpoint = backend["endpoint"]
    _check_endpoints(where, "backend.endpoint", endpoint)
    key = backend["public_key"]
    if key is None:
        key = os.path.join(state_dir, "keys", "backend.key")
    elif not isinstance(key, str) or not key:
        raise FleetConfigError("%s: backend.public_key %r: give the path of the backend's backend.key" % (where, key))
    elif path is not None:
        key = os.path.join(os.path.dirname(os.path.abspath(path)), key)
    timeout = backend["receipts_timeout_s"]
    if isinstance(timeout, bool) or not isinstance(timeout, (int, float)) or not 0 < timeout <= 3600:
        raise FleetConfigError("%s: backend.receipts_timeout_s %r must be seconds in (0, 3600], such as 5 (the "
                               "backend publishes its receipts each second)" % (where, timeout))
    return {"backend": {"endpoint": endpoint, "public_key": key, "receipts_timeout_s": float(timeout)}}


def backend_endpoints(backend: Dict[str, Any]) -> List[str]:
    """The backends whose receipts the fleet reads: `backend.endpoint` as a list (empty: none)."""
    endpoint = backend["endpoint"]
    return [] if endpoint is None else list(endpoint) if isinstance(endpoint, list) else [endpoint]


def override_endpoints(given: Sequence[str]) -> Any:
    """`fleet serve --backend` (repeatable) as a `backend.endpoint` value: None for `none`, one endpoint or a list."""
    if "none" in given:
        if len(given) > 1:
            raise FleetConfigError("--backend none cannot be combined with other --backend endpoints (%s): give "
                                   "either the backends to read or none" % ", ".join(given))
        return None
    endpoint = given[0] if len(given) == 1 else list(given)
    _check_endpoints("fleet serve", "--backend", endpoint)
    return endpoint


def _check_endpoints(where: str, key: str, endpoint: Any) -> None:
    """`endpoint`: None, one ZeroMQ endpoint, or a list of distinct ones."""
    for item in [] if endpoint is None else endpoint if isinstance(endpoint, list) and endpoint else [endpoint]:
        if not (isinstance(item, str) and _ENDPOINT.match(item) and endpoint_problem(item) is None):
            raise FleetConfigError("%s: %s %r is not a ZeroMQ endpoint: give the backend's skeletons socket "
                                   "(tcp://BACKEND-HOST:5557), a list of them (the zone backends of a split), or "
                                   "null to judge sender health by the sensors' own sockets" % (where, key, item))
    if isinstance(endpoint, list) and len(set(endpoint)) != len(endpoint):
        raise FleetConfigError("%s: %s lists an endpoint twice (%s): name each backend once"
                               % (where, key, ", ".join(endpoint)))


def _mapping(where: str, key: str, value: Any, known: Dict[str, Any]) -> Dict[str, Any]:
    if not isinstance(value, dict):
        raise FleetConfigError("%s: %s must be a mapping, got %s" % (where, key, type(value).__name__))
    unknown = sorted(str(k) for k in set(value) - set(known))
    if unknown:
        raise FleetConfigError("%s: unknown key(s) %s in %s; known: %s" % (where, ", ".join(unknown), key,
                                                                            ", ".join(sorted(known))))
    return value


def fleet_config_text(backend_endpoint: str, public_key: str) -> str:
    """The fleet.yaml `edgepose provision` writes: the receipts from the site's backend."""
    return ("# edgepose fleet: the backend whose receipts judge each new config's sender health (docs/fleet.md)\n"
            + yaml_text.dump({"backend": dict(DEFAULTS["backend"], endpoint=backend_endpoint, public_key=public_key)},
                             default_flow_style=False))
