"""Loading sensor and backend configs: YAML (safe_load) merged over the documented defaults, then validated.

`load_*_config(path)` returns the full effective config as plain nested dicts; `parse_*_config(text, source)`
does the same for YAML that arrives over the air. Every problem is a ConfigError naming the source, the key
path, the value and what is allowed; unknown keys are errors.
"""
import os
from typing import Any, Callable, Dict, Optional

import yaml

from . import yaml_text
from .config_backend import BACKEND_SCHEMA, check_backend
from .config_schema import ConfigError, Schema, apply
from .config_sensor import SENSOR_SCHEMA, check_sensor

MAX_CONFIG_BYTES = 256 * 1024

__all__ = ["ConfigError", "load_sensor_config", "load_backend_config", "parse_sensor_config",
           "parse_backend_config", "detect_kind", "dump_config", "MAX_CONFIG_BYTES"]


def _parse_yaml(text: str, source: str) -> Any:
    if len(text.encode("utf-8")) > MAX_CONFIG_BYTES:
        raise ConfigError("%s: %d bytes, larger than the %d allowed" % (source, len(text.encode("utf-8")), MAX_CONFIG_BYTES))
    try:
        return yaml_text.load(text)
    except yaml_text.YamlLimitError as error:
        raise ConfigError("%s: %s" % (source, error))
    except yaml.YAMLError as error:
        raise ConfigError("%s: not valid YAML%s" % (source, yaml_text.error_text(error)))


def _read(path: str) -> str:
    try:
        with open(path, "rb") as handle:
            raw = handle.read(MAX_CONFIG_BYTES + 1)
    except OSError as error:
        raise ConfigError("%s: cannot read the config file (%s)" % (path, error.strerror or error))
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        raise ConfigError("%s: not UTF-8 text" % path)


def _build(schema: Schema, cross_check: Callable[[Dict[str, Any]], Optional[str]], values: Any, source: str,
           base_dir: str) -> Dict[str, Any]:
    config = apply(schema, values, source, base_dir)
    problem = cross_check(config)
    if problem is not None:
        raise ConfigError("%s: %s" % (source, problem))
    return config


def parse_sensor_config(text: str, source: str = "<offer>", base_dir: str = ".") -> Dict[str, Any]:
    return _build(SENSOR_SCHEMA, check_sensor, _parse_yaml(text, source), source, base_dir)


def parse_backend_config(text: str, source: str = "<text>", base_dir: str = ".") -> Dict[str, Any]:
    return _build(BACKEND_SCHEMA, check_backend, _parse_yaml(text, source), source, base_dir)


def load_sensor_config(path: str) -> Dict[str, Any]:
    return parse_sensor_config(_read(path), path, os.path.dirname(os.path.abspath(path)))


def load_backend_config(path: str) -> Dict[str, Any]:
    return parse_backend_config(_read(path), path, os.path.dirname(os.path.abspath(path)))


def detect_kind(path: str) -> str:
    """"sensor" or "backend", from the file's top-level keys."""
    values = _parse_yaml(_read(path), path)
    keys = set(values) if isinstance(values, dict) else set()
    if keys & {"sensor", "camera", "models", "detector", "crop", "heatmap", "sender"}:
        return "sensor"
    if keys & {"calibration", "endpoints", "sync", "association", "triangulation", "tracking", "prediction"}:
        return "backend"
    raise ConfigError("%s: cannot tell a sensor config from a backend config: pass --kind sensor or --kind backend" % path)


def dump_config(config: Dict[str, Any]) -> str:
    return yaml_text.dump(config, default_flow_style=False)
