"""Every sensor config key reaches the code that uses it: the pipeline's keys by value (each set to a
non-default value, then found on the objects `device.app.pipeline_factory` builds), every key by name (read
as `section["key"]` somewhere in the sensor's code, not only validated)."""
import ast
import functools
import os

import numpy as np
import pytest
from edgepose.device import app, settings
from edgepose.proto.config_schema import Field, defaults
from edgepose.proto.config_sensor import SENSOR_SCHEMA

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# The sections the pipeline is built from, less the keys that are not numbers on it (switch, socket).
# crop.rotate, a switch, has its own test (test_device_crops_rotation.test_crop_rotate_reaches_the_tracker).
PIPELINE_KEYS = {"detector": ["period_s"], "crop": [k for k in SENSOR_SCHEMA["crop"] if k != "rotate"],
                 "heatmap": list(SENSOR_SCHEMA["heatmap"]),
                 "feedback": [k for k in SENSOR_SCHEMA["feedback"] if k not in ("enabled", "endpoint", "endpoints")]}


def _leaves(schema, prefix=()):
    for key, entry in schema.items():
        if isinstance(entry, Field):
            yield prefix + (key,)
        else:
            yield from _leaves(entry, prefix + (key,))


def _values(obj, depth=0):
    """Every number reachable from `obj` through attributes and tuple fields (a few levels deep)."""
    if isinstance(obj, (int, float)) and not isinstance(obj, bool):
        yield float(obj)
    elif depth < 3 and hasattr(obj, "_asdict"):
        for value in obj._asdict().values():
            yield from _values(value, depth + 1)
    elif depth < 3 and hasattr(obj, "__dict__") and not isinstance(obj, (np.ndarray, type)):
        for value in vars(obj).values():
            yield from _values(value, depth + 1)


class _NoStage:
    """A stage the factory only stores (no `aspect`, so crop.aspect is the config's)."""


def _distinct(default, index):
    """A valid value unlike the default and unlike every other key's (so that finding it means this key)."""
    if isinstance(default, int):
        return default + 1 + index
    return round(default * 0.9 + 0.001 * (index + 1), 6) if default else 0.001 * (index + 1)


def test_every_pipeline_key_reaches_the_objects_built_from_the_config():
    config = defaults(SENSOR_SCHEMA)
    changed = {}
    for index, (section, key) in enumerate((s, k) for s, keys in PIPELINE_KEYS.items() for k in keys):
        value = _distinct(config[section][key], index)
        assert SENSOR_SCHEMA[section][key].check(value) is None, (section, key, value)
        config[section][key] = value
        changed[section + "." + key] = value
    assert settings.feedback_settings(config).gains  # alpha + beta still below 1
    pipeline = app.pipeline_factory(config)(_NoStage(), _NoStage(), 0)
    found = set(_values(pipeline))
    found |= {v * 1e-9 for v in found}  # period_s is kept in ns
    missing = {name: value for name, value in changed.items()
               if not any(abs(value - f) <= 1e-9 * max(1.0, abs(value)) for f in found)}
    assert not missing, f"config keys that do not reach the pipeline: {missing}"


def _text(node):
    """The string a subscript or argument node holds, else None (Python 3.7's ast has Index and Str)."""
    if type(node).__name__ == "Index":
        node = node.value
    value = node.s if type(node).__name__ == "Str" else getattr(node, "value", None)
    return value if isinstance(value, str) else None


@functools.lru_cache(maxsize=1)
def _read_keys():
    """String subscripts (x["key"]) and .get("key") arguments in the sensor's code (device/, cli/, proto/
    outside the schema files)."""
    keys = set()
    for folder in ("device", "cli", "proto"):
        for name in os.listdir(os.path.join(ROOT, folder)):
            if not name.endswith(".py") or name.startswith("config_") or name.endswith("_pb2.py"):
                continue
            with open(os.path.join(ROOT, folder, name)) as handle:
                tree = ast.parse(handle.read())
            for node in ast.walk(tree):
                if isinstance(node, ast.Subscript):
                    keys.add(_text(node.slice))
                elif isinstance(node, ast.Call) and getattr(node.func, "attr", None) == "get" and node.args:
                    keys.add(_text(node.args[0]))
    return keys


@pytest.mark.parametrize("path", [".".join(p) for p in _leaves(SENSOR_SCHEMA)])
def test_every_sensor_key_is_read_by_the_sensors_code(path):
    assert path.split(".")[-1] in _read_keys(), f"sensor config key {path} is validated but never read"
