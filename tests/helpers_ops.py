"""Shared helpers for the ops tests (units, package, image): repo paths and a unit-file reader."""

import pathlib
import shutil
from typing import List, Tuple

import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
SYSTEMD_DIR = REPO / "systemd"
UNITS = sorted(p.name for p in SYSTEMD_DIR.glob("*.service"))


def unit_entries(path: pathlib.Path) -> List[Tuple[str, str, str]]:
    """(section, key, value) for every assignment, in order (unit files repeat keys such as DeviceAllow)."""
    section = ""
    out = []
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("[") and line.endswith("]"):
            section = line[1:-1]
            continue
        key, _, value = line.partition("=")
        out.append((section, key.strip(), value.strip()))
    return out


def values(path: pathlib.Path, key: str) -> List[str]:
    return [v for _, k, v in unit_entries(path) if k == key]


def require_tool(name: str, package: str) -> str:
    """The tool's path, or skip naming the package that brings it (tools/ci-apt-packages.sh installs it)."""
    found = shutil.which(name) or shutil.which(name, path="/usr/sbin:/sbin")
    if found is None:
        pytest.skip(f"{name} not installed: run `apt-get install -y {package}` "
                    "(tools/ci-apt-packages.sh installs all)")
    return found
