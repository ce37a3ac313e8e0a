"""The zones merger's config: every key, its default and its check (the schema machinery of the backend's)."""
import os
from typing import Any, Dict, Optional

import yaml
from edgepose.proto import yaml_text
from edgepose.proto.config_backend import STATE
from edgepose.proto.config_common import SECURITY_MODE, logging_section
from edgepose.proto.config_schema import (
    ConfigError,
    Field,
    apply,
    endpoint,
    identifier,
    number,
    optional,
    positive_int,
    text,
)
from edgepose.proto.topics import SKELETONS_ENDPOINT

MAX_ZONES = 256


def _zone_list(value: Any) -> Optional[str]:
    ok = isinstance(value, list) and 1 <= len(value) <= MAX_ZONES and all(isinstance(v, dict) for v in value)
    return None if ok else f"expected a list of 1 to {MAX_ZONES} zones, each a mapping with name and skeletons"


ZONE_SCHEMA = {
    "name": Field(None, identifier, "the zone's name (zone1, ...)"),
    "skeletons": Field(None, endpoint, "the zone backend's Skeletons3D endpoint to connect to (tcp://HOST:PORT)"),
    "server_key": Field(None, optional(text), "the zone backend's public NAME.key (curve mode)", True),
}

MERGER_SCHEMA = {
    "zones": Field(None, _zone_list, "the zone backends: name, skeletons endpoint, server_key"),
    "endpoints": {
        "skeletons": Field(SKELETONS_ENDPOINT, endpoint, "PUB socket of the merged Skeletons3D for consumers"),
    },
    "sync": {
        "max_skew_s": Field(0.02, number(0, 10), "zone messages this close to a set's time belong to it"),
        "max_wait_s": Field(0.25, number(0, 10), "longest a set waits for the other zones' messages after its first "
                            "(paid only when a zone is late: above the spread of the zone backends' latencies)"),
        "zone_timeout_s": Field(2.0, number(0, 3600, low_open=True), "a zone silent this long is not waited for"),
    },
    "association": {
        "gate_sigmas": Field(3.0, number(0, 100, low_open=True), "largest mean joint Mahalanobis distance (sum of "
                             "the two zones' covariances) of two zone tracks that become one person"),
        "max_distance_m": Field(0.5, number(0, 100, low_open=True), "... and largest mean joint distance, metres"),
        "release_m": Field(1.0, number(0, 100, low_open=True), "two zone tracks with one global id stay one person "
                           "until their mean joint distance exceeds this (hysteresis at the borders)"),
        "sigma_floor_m": Field(0.1, number(0, 10, low_open=True), "added in quadrature to each zone's joint sigmas, metres (the "
                               "zones share border cameras, so their errors are correlated; a zone's estimate at the "
                               "edge of its cameras' views is often further off than its covariance says)"),
        "min_joints": Field(2, positive_int, "joints two zone tracks must both have to be compared (a zone may see "
                            "only a few joints of a person at the edge of its views)"),
        "absorb_m": Field(0.25, number(0, 10, low_open=True), "two tracks of one zone within this mean joint "
                          "distance are one body published twice by the zone (two bodies cannot be this close)"),
        "max_extrapolation_s": Field(0.1, number(0, 10), "a zone track is brought to the set's time by its velocity "
                                     "over at most this gap"),
    },
    "ids": {
        "max_age_s": Field(1.0, number(0, 3600, low_open=True), "a zone track unpublished this long loses its "
                           "global id; a global id lives while any zone track holds it"),
        "reacquire_s": Field(1.0, number(0, 3600), "a person with no linked zone track takes the id of a person "
                             "lost at most this long ago near where it would be now (association.max_distance_m)"),
    },
    "output": {"jsonl": Field(None, optional(text), "also write the merged Skeletons3D as JSON lines here", True, True)},
    "logging": logging_section(),
    "security": {
        "mode": SECURITY_MODE,
        "secret_key": Field(STATE + "keys/merger.key_secret", text, "the merger's merger.key_secret (0600); its "
                            "merger.key goes into every zone backend's allow-list", True),
        "allowed_keys_dir": Field(STATE + "allowed", text, "folder of the consumers' public keys", True),
    },
}


def parse_merger_config(text_: str, source: str = "<text>", base_dir: str = ".") -> Dict[str, Any]:
    """The effective merger config of YAML `text_`; ConfigError names the source, key, value and fix."""
    try:
        values = yaml_text.load(text_)
    except (yaml_text.YamlLimitError, yaml.YAMLError) as error:
        raise ConfigError(f"{source}: not valid YAML{yaml_text.error_text(error)}") from None
    config = apply(MERGER_SCHEMA, values, source, base_dir)
    config["zones"] = [apply(ZONE_SCHEMA, zone, source, base_dir, f"zones[{i}].")
                       for i, zone in enumerate(config["zones"])]
    names = [zone["name"] for zone in config["zones"]]
    for i, zone in enumerate(config["zones"]):
        for key in ("name", "skeletons"):
            if zone[key] is None:
                raise ConfigError(f"{source}: zones[{i}].{key}: missing; every zone needs a name and skeletons")
        if config["security"]["mode"] == "curve" and not zone["server_key"]:
            raise ConfigError(f"{source}: zones[{i}].server_key: missing in curve mode; point it at the zone "
                              "backend's public NAME.key")
    if len(set(names)) != len(names):
        raise ConfigError(f"{source}: zones: names {names!r} repeat; give every zone its own name")
    return config


def load_merger_config(path: str) -> Dict[str, Any]:
    try:
        with open(path, encoding="utf-8") as handle:
            content = handle.read()
    except (OSError, UnicodeDecodeError) as error:
        raise ConfigError(f"{path}: cannot read the merger config ({error})") from None
    return parse_merger_config(content, path, os.path.dirname(os.path.abspath(path)))
