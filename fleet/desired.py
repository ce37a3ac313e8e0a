"""The desired configs: the text each sensor is offered, the version a pushed file asks for, and the history of
offers and acks persisted in the fleet's state folder."""
import json
import os
import time
from typing import Any, Dict, List, Optional

import yaml
from edgepose.proto import files, yaml_text
from edgepose.proto.config import ConfigError, parse_sensor_config
from edgepose.proto.config_schema import config_version
from edgepose.proto.files import text_sha256 as sha256_text

from .requests import FleetError


def render_offer(text: str, sensor_id: str, version: int) -> str:
    """The YAML a sensor gets: `text` with its `sensor.id` and `version` set, validated like config check."""
    try:
        doc = yaml_text.load(text)
    except (yaml.YAMLError, yaml_text.YamlLimitError) as exc:
        raise FleetError("not valid YAML%s" % yaml_text.error_text(exc))
    if doc is None:
        doc = {}
    if not isinstance(doc, dict):
        raise FleetError("the config must be a mapping of keys, got %s" % type(doc).__name__)
    sensor = doc.get("sensor") or {}
    if not isinstance(sensor, dict):
        raise FleetError("sensor: expected a mapping such as {id: cam1}")
    if sensor.get("id", sensor_id) != sensor_id:
        raise FleetError("sensor.id %r in the file is not the target sensor %r: drop sensor.id from the file"
                         % (sensor.get("id"), sensor_id))
    doc = dict(doc, version=version, sensor=dict(sensor, id=sensor_id))
    rendered = yaml_text.dump(doc, default_flow_style=False)
    try:
        parse_sensor_config(rendered, "config for %s v%d" % (sensor_id, version))
    except ConfigError as exc:
        raise FleetError(str(exc))
    return rendered


class FleetState:
    """The desired configs and their history, persisted in `folder` (each change written atomically)."""

    def __init__(self, folder: str):
        self.folder = folder
        os.makedirs(os.path.join(folder, "sensors"), exist_ok=True)
        self.history: Dict[str, List[Dict[str, Any]]] = {}
        for name in sorted(os.listdir(os.path.join(folder, "sensors"))):
            if name.endswith(".json"):
                self.history[name[:-5]] = self._load(os.path.join(folder, "sensors", name))["history"]
        all_path = os.path.join(folder, "all.json")
        self.all: Optional[Dict[str, Any]] = self._load(all_path) if os.path.exists(all_path) else None

    @staticmethod
    def _load(path: str) -> Dict[str, Any]:
        with open(path) as handle:
            return json.load(handle)

    def _save(self, sensor_id: str) -> None:
        files.write_atomic(os.path.join(self.folder, "sensors", sensor_id + ".json"),
                           json.dumps({"history": self.history[sensor_id]}, indent=1).encode("utf-8"))

    def desired(self, sensor_id: str) -> Optional[Dict[str, Any]]:
        entries = self.history.get(sensor_id)
        return entries[-1] if entries else None

    def add(self, sensor_id: str, text: str, version: int, origin: str) -> Dict[str, Any]:
        entry = {"version": version, "yaml": text, "sha256": sha256_text(text), "origin": origin,
                 "pushed_ns": time.time_ns(), "result": None, "error": ""}
        self.history.setdefault(sensor_id, []).append(entry)
        self._save(sensor_id)
        return entry

    def record_ack(self, sensor_id: str, version: int, result: str, error: str) -> bool:
        """Record the ack of an offered version; False when no such version was offered."""
        for entry in reversed(self.history.get(sensor_id, [])):
            if entry["version"] == version:
                entry["result"], entry["error"] = result, error
                self._save(sensor_id)
                return True
        return False

    def set_all(self, text: str, version: int) -> None:
        self.all = {"version": version, "yaml": text}
        files.write_atomic(os.path.join(self.folder, "all.json"), json.dumps(self.all).encode("utf-8"))


def file_version(text: str) -> Optional[int]:
    """The `version` a pushed file asks for (None: the next one); FleetError when it is malformed."""
    try:
        doc = yaml_text.load(text)
    except (yaml.YAMLError, yaml_text.YamlLimitError) as exc:
        raise FleetError("not valid YAML%s" % yaml_text.error_text(exc))
    version = doc.get("version") if isinstance(doc, dict) else None
    if version is not None and config_version(version) is not None:
        raise FleetError("version: %s, got %r" % (config_version(version), version))
    return version
