#!/usr/bin/env python3
"""Build the edgepose Debian package for Mendel (Coral Dev Board): ``edgepose_<version>_all.deb``.

    python3 images/build_deb.py --out dist/ [--models DIR]

Only what the sensor needs goes in: the ``edgepose.proto``, ``edgepose.device`` and ``edgepose.cli``
packages (under Debian's ``/usr/lib/python3/dist-packages``), the ``edgepose`` launcher, the sensor and
first-boot units, the default config and models as conffiles, the chrony template. ``dpkg-deb
--root-owner-group`` makes every file root-owned without needing root or fakeroot.
"""

import argparse
import hashlib
import os
import re
import shutil
import subprocess
import sys
import tempfile
from typing import Dict, List, Optional

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
HERE = os.path.join(REPO, "images", "deb")

PACKAGE = "edgepose"
PYTHON_PACKAGES = ("proto", "device", "cli")  # the board runs no backend or simulator
PYTHON_FILES = re.compile(r".*\.(py|proto)$")
# The versions the code is tested with in the board-runtime job (docs/board.md): Debian 10's own.
DEPENDS = ("python3 (>= 3.7), python3-numpy (>= 1:1.16.2), python3-zmq (>= 17.1.2), python3-yaml (>= 3.13), "
           "python3-protobuf (>= 3.6.1), python3-opencv (>= 3.2), python3-scipy (>= 1.1.0), python3-pycoral, "
           "python3-tflite-runtime")
RECOMMENDS = "chrony"
UNITS = ("edgepose-sensor.service", "edgepose-firstboot.service")
MAINTAINER_SCRIPTS = ("postinst", "prerm", "postrm")

SITE = "usr/lib/python3/dist-packages/edgepose"
UNIT_DIR = "lib/systemd/system"  # Mendel (Debian 10) has no merged /usr
CONFIG_DIR = "etc/edgepose"
MODELS_DIR = CONFIG_DIR + "/models"


SENSOR_HEADER = """\
# edgepose sensor: the packaged default. The live config is /var/lib/edgepose/sensor.yaml: first boot
# writes it from the board's provisioning bundle (or copies this file when there is none) and the fleet's
# config agent updates it. Keys left out take the defaults `edgepose config check` shows.
"""


class BuildError(RuntimeError):
    """The package cannot be built; the message says what is missing and how to get it."""


def project_version(pyproject: str) -> str:
    """``[project] version`` of pyproject.toml, checked to be a Debian-valid upstream version."""
    with open(pyproject, "rb") as f:
        text = f.read().decode("utf-8")
    match = re.search(r'(?ms)^\[project\]\s*$.*?^version\s*=\s*"([^"]+)"', text)
    if not match:
        raise BuildError(f"{pyproject} has no [project] version = \"...\"")
    version = match.group(1)
    if not re.match(r"^[0-9][A-Za-z0-9.+~-]*$", version):
        raise BuildError(f"version {version!r} in {pyproject} is not a valid Debian version")
    return version


def _copy(src: str, dst: str, mode: int) -> None:
    os.makedirs(os.path.dirname(dst), exist_ok=True)
    shutil.copyfile(src, dst)
    os.chmod(dst, mode)


def stage_tree(stage: str, models: Optional[str] = None) -> List[str]:
    """Lay out the package's files under ``stage``; returns the conffiles (absolute paths on the board)."""
    for name in PYTHON_PACKAGES:
        folder = os.path.join(REPO, name)
        for entry in sorted(os.listdir(folder)):
            if PYTHON_FILES.match(entry) and os.path.isfile(os.path.join(folder, entry)):
                _copy(os.path.join(folder, entry), os.path.join(stage, SITE, name, entry), 0o644)
    _copy(os.path.join(HERE, "edgepose"), os.path.join(stage, "usr/bin/edgepose"), 0o755)
    _copy(os.path.join(HERE, "setup-system"), os.path.join(stage, "usr/lib/edgepose/setup-system"), 0o755)
    for unit in UNITS:
        _copy(os.path.join(REPO, "systemd", unit), os.path.join(stage, UNIT_DIR, unit), 0o644)
    _copy(os.path.join(REPO, "systemd", "chrony-edgepose.conf"),
          os.path.join(stage, "usr/share/edgepose/chrony-edgepose.conf"), 0o644)
    docs = os.path.join(stage, "usr/share/doc", PACKAGE)
    _copy(os.path.join(HERE, "copyright"), os.path.join(docs, "copyright"), 0o644)
    _copy(os.path.join(REPO, "images", "DEPLOY.md"), os.path.join(docs, "DEPLOY.md"), 0o644)
    conffiles = ["/" + CONFIG_DIR + "/sensor.yaml"]
    os.makedirs(os.path.join(stage, MODELS_DIR), exist_ok=True)
    with open(os.path.join(stage, CONFIG_DIR, "sensor.yaml"), "w") as f:
        f.write(default_sensor_config())
    os.chmod(os.path.join(stage, CONFIG_DIR, "sensor.yaml"), 0o644)
    if models is not None:
        if not os.path.isdir(models):
            raise BuildError(f"--models {models} is not a folder: pass the folder `edgepose models fetch` "
                             "wrote, or leave --models out")
        for entry in sorted(os.listdir(models)):
            if os.path.isfile(os.path.join(models, entry)):
                _copy(os.path.join(models, entry), os.path.join(stage, MODELS_DIR, entry), 0o644)
                conffiles.append("/" + MODELS_DIR + "/" + entry)
    return conffiles


def default_sensor_config() -> str:
    """/etc/edgepose/sensor.yaml: the defaults every provisioned board starts from, checked by the schema."""
    from edgepose.cli.provision import BOARD_DEFAULTS, yaml_text
    from edgepose.proto.config import parse_sensor_config

    text = SENSOR_HEADER + yaml_text(BOARD_DEFAULTS)
    parse_sensor_config(text, "packaged sensor.yaml")
    return text


def md5sums(stage: str, exclude: List[str]) -> str:
    """DEBIAN/md5sums: one ``md5  path`` line per regular file, conffiles left out (dpkg keeps theirs)."""
    lines = []
    for folder, dirs, files in os.walk(stage):
        dirs[:] = sorted(d for d in dirs if not (folder == stage and d == "DEBIAN"))
        for name in sorted(files):
            path = os.path.join(folder, name)
            rel = os.path.relpath(path, stage)
            if "/" + rel not in exclude and not os.path.islink(path):
                with open(path, "rb") as f:
                    lines.append(f"{hashlib.md5(f.read()).hexdigest()}  {rel}\n")
    return "".join(lines)


def _installed_size_kib(stage: str) -> int:
    total = 0
    for folder, _, files in os.walk(stage):
        total += 1
        for name in files:
            total += (os.lstat(os.path.join(folder, name)).st_size + 1023) // 1024
    return total


def control_fields(version: str, installed_size: int) -> Dict[str, str]:
    return {
        "Package": PACKAGE,
        "Version": version,
        "Architecture": "all",
        "Maintainer": "edgepose team <edgepose@localhost>",
        "Installed-Size": str(installed_size),
        "Depends": DEPENDS,
        "Recommends": RECOMMENDS,
        "Section": "science",
        "Priority": "optional",
        "Description": "smart edge sensor for real-time multi-view 3D human pose estimation\n"
                       " Runs 2D human pose estimation on a Google Coral Dev Board (Edge TPU) and streams\n"
                       " the skeletons to the edgepose backend, which fuses the views in 3D and sends\n"
                       " semantic feedback back to the sensor. Includes the systemd units and first-boot\n"
                       " provisioning.",
    }


def build(out_dir: str, models: Optional[str] = None, version: Optional[str] = None) -> str:
    """Build the package into ``out_dir``; returns the .deb's path."""
    dpkg_deb = shutil.which("dpkg-deb")
    if dpkg_deb is None:
        raise BuildError("dpkg-deb not found: run `apt-get install -y dpkg` (tools/ci-apt-packages.sh)")
    version = version or project_version(os.path.join(REPO, "pyproject.toml"))
    os.makedirs(out_dir, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="edgepose-deb-") as stage:
        os.chmod(stage, 0o755)
        conffiles = stage_tree(stage, models)
        debian = os.path.join(stage, "DEBIAN")
        os.makedirs(debian)
        fields = control_fields(version, _installed_size_kib(stage))
        with open(os.path.join(debian, "control"), "w") as f:
            f.write("".join(f"{key}: {value}\n" for key, value in fields.items()))
        with open(os.path.join(debian, "conffiles"), "w") as f:
            f.write("".join(path + "\n" for path in conffiles))
        with open(os.path.join(debian, "md5sums"), "w") as f:
            f.write(md5sums(stage, exclude=conffiles))
        for script in MAINTAINER_SCRIPTS:
            _copy(os.path.join(HERE, script), os.path.join(debian, script), 0o755)
        for folder, dirs, _ in os.walk(stage):
            for name in dirs:
                os.chmod(os.path.join(folder, name), 0o755)
        out = os.path.join(out_dir, f"{PACKAGE}_{version}_all.deb")
        result = subprocess.run([dpkg_deb, "--root-owner-group", "-Zxz", "--build", stage, out],
                                capture_output=True, text=True)
        if result.returncode != 0:
            raise BuildError(f"dpkg-deb failed: {result.stderr.strip()}")
    return out


def main(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="dist", help="folder for the .deb (default dist/)")
    parser.add_argument("--models", help="folder of model files to ship in /etc/edgepose/models (conffiles)")
    parser.add_argument("--version", help="package version (default: pyproject.toml's)")
    args = parser.parse_args(argv)
    try:
        print(build(args.out, args.models, args.version))
    except BuildError as exc:
        print(f"build_deb: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
