"""A small schema for YAML configs: each key has a default, a check and a line of documentation.

Hand-written rather than jsonschema because the board's Python 3.7 has no jsonschema package, and because the
error must read `camera.fps: expected a positive integer, got "thirty"` (the file, the key path, the value
and what is allowed), which generic validators do not phrase.
"""
import copy
import os
import reprlib
from typing import Any, Callable, Dict, List, NamedTuple, Optional, Tuple

Check = Callable[[Any], Optional[str]]   # None when the value is fine, else "expected ..."


class ConfigError(ValueError):
    """A config that cannot be used; the text names the file, the key path, the value and what is allowed."""


class Field(NamedTuple):
    default: Any
    check: Check
    doc: str
    is_path: bool = False   # relative paths are resolved against the config file's folder
    is_output: bool = False  # a path the process writes (not expected to exist yet)


Schema = Dict[str, Any]     # key -> Field or nested Schema

_PREVIEW = reprlib.Repr()
_PREVIEW.maxlevel, _PREVIEW.maxlist, _PREVIEW.maxdict, _PREVIEW.maxstring, _PREVIEW.maxother = 2, 4, 4, 40, 40


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def positive_int(value: Any) -> Optional[str]:
    return None if _is_int(value) and value > 0 else "expected a positive integer"


MAX_VERSION = 2 ** 32 - 1   # config versions travel as uint32 (Frame2D.config_version, fleet messages)


def int_range(low: int, high: int) -> Check:
    """An integer in [low, high]."""
    def check(value: Any) -> Optional[str]:
        return None if _is_int(value) and low <= value <= high else "expected an integer from %d to %d" % (low, high)
    return check


config_version = int_range(1, MAX_VERSION)


def non_negative_int(value: Any) -> Optional[str]:
    return None if _is_int(value) and value >= 0 else "expected an integer >= 0"


def number(low: float = float("-inf"), high: float = float("inf"), low_open: bool = False,
           high_open: bool = False) -> Check:
    """A number in [low, high] (or open at either end)."""
    left, right = "(" if low_open else "[", ")" if high_open else "]"
    allowed = "expected a number in %s%g, %g%s" % (left, low, high, right)

    def check(value: Any) -> Optional[str]:
        if not _is_number(value) or value != value:
            return allowed
        if value < low or value > high or (low_open and value == low) or (high_open and value == high):
            return allowed
        return None
    return check


def boolean(value: Any) -> Optional[str]:
    return None if isinstance(value, bool) else "expected true or false"


def text(value: Any) -> Optional[str]:
    return None if isinstance(value, str) and value.strip() else "expected a non-empty string"


def identifier(value: Any) -> Optional[str]:
    ok = isinstance(value, str) and 0 < len(value) <= 64 and all(c.isalnum() or c in "-_." for c in value)
    return None if ok else "expected 1 to 64 letters, digits, '-', '_' or '.'"


def endpoint(value: Any) -> Optional[str]:
    ok = isinstance(value, str) and value.split("://", 1)[0] in ("tcp", "ipc", "inproc") and "://" in value
    if ok and value.startswith("tcp://") and not _tcp_port(value.rsplit(":", 1)[1]):
        return "expected a tcp port from 1 to 65535 (or * for any free one) after the host, such as tcp://host:5555"
    return None if ok else "expected a ZeroMQ endpoint such as tcp://host:5555 or ipc:///path"


def _tcp_port(text: str) -> bool:
    """A port ZeroMQ binds as written: it takes 99999 as 34463 (mod 65536), -1 as 65535 and 0 as any port."""
    return text == "*" or (text.isdigit() and 0 < int(text) <= 65535)


def endpoint_list(most: int) -> Check:
    """A list of 1 to `most` distinct ZeroMQ endpoints (`endpoint`), each named by its position when wrong."""
    allowed = "expected a list of 1 to %d distinct ZeroMQ endpoints such as [tcp://zoneA:5555, tcp://zoneB:5555]" % most

    def check(value: Any) -> Optional[str]:
        if not isinstance(value, list) or not 0 < len(value) <= most:
            return allowed
        for position, item in enumerate(value):
            if endpoint(item) is not None:
                return "item %d (%s) is not a ZeroMQ endpoint: %s" % (position + 1, _show(item), allowed)
        if len(set(value)) < len(value):
            return "an endpoint is listed twice (it would get every frame twice): " + allowed
        return None
    return check


def choice(*allowed: Any) -> Check:
    def check(value: Any) -> Optional[str]:
        return None if value in allowed else "expected one of %s" % ", ".join(str(a) for a in allowed)
    return check


def optional(inner: Check) -> Check:
    """`inner`, or null."""
    def check(value: Any) -> Optional[str]:
        problem = None if value is None else inner(value)
        return None if problem is None else problem + " or null"
    return check


def defaults(schema: Schema) -> Dict[str, Any]:
    """The config that an empty file gives."""
    return {key: defaults(entry) if isinstance(entry, dict) else copy.deepcopy(entry.default)
            for key, entry in schema.items()}


def apply(schema: Schema, values: Any, source: str, base_dir: str, prefix: str = "") -> Dict[str, Any]:
    """Merge `values` over the schema's defaults, checking every key; raise ConfigError on the first problem."""
    where = prefix.rstrip(".") or "top level"
    if values is None:
        values = {}
    if not isinstance(values, dict):
        raise ConfigError("%s: %s: expected a mapping of keys, got %s" % (source, where, _show(values)))
    unknown = sorted(str(key) for key in values if key not in schema)
    if unknown:
        raise ConfigError("%s: %s%s: unknown key; known keys at %s: %s"
                          % (source, prefix, unknown[0], where, ", ".join(sorted(schema))))
    result = {}
    for key, entry in schema.items():
        path = prefix + key
        if isinstance(entry, dict):
            result[key] = apply(entry, values.get(key), source, base_dir, path + ".")
            continue
        value = values.get(key, copy.deepcopy(entry.default))
        problem = entry.check(value)
        if problem is not None:
            raise ConfigError("%s: %s: %s, got %s" % (source, path, problem, _show(value)))
        if entry.is_path and isinstance(value, str) and not os.path.isabs(value):
            value = os.path.normpath(os.path.join(base_dir, value))
        result[key] = value
    return result


def input_files(schema: Schema, config: Dict[str, Any], prefix: str = "") -> List[Tuple[str, str]]:
    """(key path, file) of every input file the effective `config` names (outputs and nulls left out)."""
    found = []
    for key, entry in schema.items():
        if isinstance(entry, dict):
            found += input_files(entry, config.get(key) or {}, prefix + key + ".")
        elif entry.is_path and not entry.is_output and isinstance(config.get(key), str):
            found.append((prefix + key, config[key]))
    return found


def describe(schema: Schema, prefix: str = "") -> List[str]:
    """One line per key: path, default and documentation (for --help texts and the README)."""
    lines = []
    for key, entry in schema.items():
        if isinstance(entry, dict):
            lines += describe(entry, prefix + key + ".")
        else:
            lines.append("%s (default %s): %s" % (prefix + key, _show(entry.default), entry.doc))
    return lines


def _show(value: Any) -> str:
    """A bounded preview: a value from outside may be huge or shared many times over (YAML aliases)."""
    if isinstance(value, str):
        return '"%s"' % value[:80]
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    return _PREVIEW.repr(value)[:80]
