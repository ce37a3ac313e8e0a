#!/usr/bin/env python3
"""Customise a Mendel root file system image for mass flashing, without mounting it (no root needed).

    python3 images/flash_image.py --rootfs rootfs_arm64.img --out cam1_rootfs.img \\
        [--deb dist/edgepose_0.1.0_all.deb] [--bundle bundles/cam1]

Writes a copy of the ext4 image with the edgepose package's files, the sensor and first-boot units
enabled (their ``multi-user.target.wants`` links) and, with ``--bundle``, the board's provisioning bundle
in ``/var/lib/edgepose-bundle`` for first boot to apply. The image is edited with e2fsprogs' ``debugfs -w``
(no loop mount, no chroot, works for an arm64 image on any host) and checked with ``e2fsck -fn`` before
and after; a corrupt, sparse or non-ext4 image is refused. Without ``--deb`` the package is built from
this checkout first.
"""

import argparse
import hashlib
import os
import shutil
import stat
import struct
import subprocess
import sys
import tempfile
from typing import Dict, List, NamedTuple, Optional

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import build_deb  # noqa: E402

DPKG_STATUS = "/var/lib/dpkg/status"
DPKG_INFO = "/var/lib/dpkg/info"
BUNDLE_DIR = "/var/lib/edgepose-bundle"  # where edgepose-firstboot.service looks in the root fs
WANTS = "/etc/systemd/system/multi-user.target.wants"
ENABLED_UNITS = build_deb.UNITS

EXT_MAGIC = 0xEF53
INCOMPAT_EXTENTS = 0x40
ANDROID_SPARSE_MAGIC = 0xED26FF3A


class ImageError(RuntimeError):
    """The image cannot be used or written; the message names the image and the fix."""


class Entry(NamedTuple):
    """One thing to put into the image: a directory, a file (from ``source``) or a symlink (to ``target``)."""

    path: str
    kind: str  # "dir" | "file" | "link"
    mode: int = 0o755
    source: str = ""
    target: str = ""


def _tool(name: str) -> str:
    found = shutil.which(name) or shutil.which(name, path="/usr/sbin:/sbin")
    if found is None:
        raise ImageError(f"{name} not found: run `apt-get install -y e2fsprogs`")
    return found


def check_ext4(image: str) -> None:
    """Refuse anything but a consistent raw ext4 image, saying what it is instead."""
    try:
        with open(image, "rb") as f:
            head = f.read(2048)
    except OSError as exc:
        raise ImageError(f"cannot read image {image}: {exc.strerror}") from None
    if len(head) >= 4 and struct.unpack_from("<I", head, 0)[0] == ANDROID_SPARSE_MAGIC:
        raise ImageError(f"{image} is an Android sparse image: convert it first with "
                         f"`simg2img {image} {image}.raw` (package android-sdk-libsparse-utils)")
    if len(head) < 2048 or struct.unpack_from("<H", head, 1024 + 0x38)[0] != EXT_MAGIC:
        raise ImageError(f"{image} is not an ext2/3/4 file system image (no ext superblock at 1024): "
                         "pass Mendel's rootfs image (rootfs_arm64.img), not the boot or whole-disk image")
    incompat = struct.unpack_from("<I", head, 1024 + 0x60)[0]
    if not incompat & INCOMPAT_EXTENTS:
        raise ImageError(f"{image} is an ext2/ext3 file system, not ext4 (no extents feature): "
                         "pass Mendel's ext4 rootfs image")
    result = subprocess.run([_tool("e2fsck"), "-fn", image], capture_output=True, text=True)
    if result.returncode != 0:
        findings = [line.strip() for line in (result.stderr + result.stdout).splitlines()
                    if line.strip() and not line.startswith(("Pass ", "e2fsck "))]
        raise ImageError(f"{image} is a damaged ext4 file system (e2fsck -fn exit {result.returncode}: "
                         f"{'; '.join(findings[:3])}); re-download or re-extract the image, "
                         "or repair a copy with e2fsck -f")


def package_entries(deb: str, stage: str) -> List[Entry]:
    """The .deb's files, extracted to ``stage``, as entries (modes as packaged)."""
    subprocess.run(["dpkg-deb", "-x", deb, stage], check=True, capture_output=True)
    return tree_entries(stage, "/")


def tree_entries(folder: str, dest: str) -> List[Entry]:
    """Entries for ``folder``'s contents placed at ``dest`` in the image, parents before children."""
    out = []
    for here, dirs, files in os.walk(folder):
        dirs.sort()
        rel = os.path.relpath(here, folder)
        base = dest if rel == "." else os.path.join(dest, rel)
        if rel != ".":
            out.append(Entry(base, "dir", stat.S_IMODE(os.stat(here).st_mode)))
        for name in sorted(files):
            src = os.path.join(here, name)
            path = os.path.join(base, name)
            if os.path.islink(src):
                out.append(Entry(path, "link", 0o777, target=os.readlink(src)))
            else:
                out.append(Entry(path, "file", stat.S_IMODE(os.stat(src).st_mode), source=src))
    return out


def dpkg_entries(image: str, deb: str, stage: str, work: str) -> List[Entry]:
    """Register the package in the image's dpkg database, as `dpkg -i` would have.

    So `dpkg -l`, `dpkg --verify` and a later `apt install ./edgepose_<new>_all.deb` (an upgrade, with
    its prerm/postinst) see it. Its postinst cannot run here (another architecture, no chroot): what it
    does, the first-boot unit's setup-system does. Returns nothing when the image has no dpkg database.
    """
    status_path = os.path.join(work, "status")
    _run_debugfs(image, [f"dump {DPKG_STATUS} {_quote(status_path)}"], write=False)
    if not os.path.isfile(status_path):
        return []
    control = os.path.join(work, "control")
    subprocess.run(["dpkg-deb", "-e", deb, control], check=True, capture_output=True)
    fields = _control_fields(os.path.join(control, "control"))
    name = fields["Package"]
    conffiles = _read_lines(os.path.join(control, "conffiles"))
    paragraph = [f"Package: {name}", "Status: install ok installed"]
    paragraph += [f"{k}: {v}" for k, v in fields.items() if k not in ("Package", "Description")]
    paragraph.append("Conffiles:")
    paragraph += [f" {path} {_md5(os.path.join(stage, path.lstrip('/')))}" for path in conffiles]
    paragraph.append(f"Description: {fields['Description']}")
    with open(status_path) as f:
        kept = [p for p in f.read().split("\n\n") if p.strip() and not p.startswith(f"Package: {name}\n")]
    with open(status_path, "w") as f:
        f.write("\n\n".join(p.strip("\n") for p in kept + ["\n".join(paragraph)]) + "\n")
    info = os.path.join(work, "info")
    os.makedirs(info)
    paths = ["/."] + [e.path for e in tree_entries(stage, "/")]
    with open(os.path.join(info, f"{name}.list"), "w") as f:
        f.write("".join(p + "\n" for p in paths))
    for entry in sorted(os.listdir(control)):
        if entry != "control":
            shutil.copy2(os.path.join(control, entry), os.path.join(info, f"{name}.{entry}"))
    return [Entry(DPKG_STATUS, "file", 0o644, source=status_path)] + tree_entries(info, DPKG_INFO)


def _control_fields(path: str) -> Dict[str, str]:
    fields: Dict[str, str] = {}
    key = ""
    for line in _read_lines(path):
        if line.startswith(" ") and key:
            fields[key] += "\n" + line
        else:
            key, _, value = line.partition(":")
            fields[key] = value.strip()
    return fields


def _read_lines(path: str) -> List[str]:
    if not os.path.isfile(path):
        return []
    with open(path) as f:
        return [line for line in f.read().splitlines() if line]


def _md5(path: str) -> str:
    with open(path, "rb") as f:
        return hashlib.md5(f.read()).hexdigest()


def enable_entries() -> List[Entry]:
    """What `systemctl enable` makes for the units: their wants links (and the folders on the way)."""
    out = [Entry(path, "dir") for path in ("/etc/systemd", "/etc/systemd/system", WANTS)]
    return out + [Entry(f"{WANTS}/{unit}", "link", 0o777, target=f"/{build_deb.UNIT_DIR}/{unit}")
                  for unit in ENABLED_UNITS]


def bundle_entries(bundle: str) -> List[Entry]:
    """The provisioning bundle (validated), root-only, where first boot looks for it."""
    from edgepose.cli import provision

    try:
        provision.load_bundle(bundle)
    except ValueError as exc:
        raise ImageError(f"bundle {bundle} cannot be used: {exc}") from None
    return ([Entry("/var", "dir"), Entry("/var/lib", "dir"), Entry(BUNDLE_DIR, "dir", 0o700)]
            + tree_entries(bundle, BUNDLE_DIR))


def _quote(path: str) -> str:
    if any(c in path for c in '"\n\\'):
        raise ImageError(f"path {path!r} cannot be written into the image: rename it")
    return f'"{path}"'


def _run_debugfs(image: str, commands: List[str], write: bool) -> str:
    """Run a debugfs script; with ``write`` any error fails (a half-done edit is never kept)."""
    with tempfile.NamedTemporaryFile("w", suffix=".debugfs", delete=False) as f:
        f.write("\n".join(commands) + "\n")
        script = f.name
    try:
        args = [_tool("debugfs")] + (["-w"] if write else []) + ["-f", script, image]
        result = subprocess.run(args, capture_output=True, text=True)
    finally:
        os.unlink(script)
    errors = [line for line in result.stderr.splitlines() if line and not line.startswith("debugfs ")]
    if result.returncode != 0 or (write and errors):
        raise ImageError(f"debugfs failed on {image}: {'; '.join(errors) or result.returncode}")
    return result.stdout


def existing_modes(image: str, paths: List[str]) -> Dict[str, int]:
    """Mode (with file type bits) of each of ``paths`` that exists in the image, from `ls -p` of parents."""
    parents = sorted({os.path.dirname(p) for p in paths})
    out = _run_debugfs(image, [f"ls -p {_quote(p)}" for p in parents], write=False)  # missing ones: skipped
    found = {}
    current = None
    for line in out.splitlines():
        if line.startswith("debugfs: ls -p "):
            current = line[len("debugfs: ls -p "):].strip('"')
            continue
        fields = line.split("/")  # /inode/mode/uid/gid/name/size/
        if current is not None and len(fields) >= 7 and fields[5] not in (".", ".."):
            found[os.path.join(current, fields[5])] = int(fields[2], 8)
    return found


def write_entries(image: str, entries: List[Entry]) -> None:
    """Create or replace every entry in the image (root-owned, with its mode), in one debugfs run."""
    unique = list({e.path: e for e in reversed(entries)}.values())[::-1]  # first of each path wins
    have = existing_modes(image, [e.path for e in unique])
    commands = []
    for e in unique:
        mode = have.get(e.path)
        if mode is not None and stat.S_ISLNK(mode) and e.kind == "dir":
            raise ImageError(f"{e.path} is a symlink in the image (a merged /usr?): this image layout "
                             "is not supported; use a Mendel (Debian 10) rootfs")
        if e.kind == "dir":
            if mode is None:
                commands.append(f"mkdir {_quote(e.path)}")
            elif not stat.S_ISDIR(mode):
                raise ImageError(f"{e.path} exists in the image but is not a folder: cannot install there")
            else:
                continue  # keep an existing folder's owner and mode
            type_bits = stat.S_IFDIR
        else:
            if mode is not None:
                if stat.S_ISDIR(mode):
                    raise ImageError(f"{e.path} is a folder in the image: cannot replace it with a file")
                commands.append(f"rm {_quote(e.path)}")
            if e.kind == "file":
                commands.append(f"write {_quote(e.source)} {_quote(e.path)}")
                type_bits = stat.S_IFREG
            else:
                commands.append(f"symlink {_quote(e.path)} {_quote(e.target)}")
                continue  # symlinks are 0777 root-owned as created
        commands += [f"sif {_quote(e.path)} mode 0{type_bits | e.mode:o}",
                     f"sif {_quote(e.path)} uid 0", f"sif {_quote(e.path)} gid 0"]
    _run_debugfs(image, commands, write=True)


def customise(rootfs: str, out: str, deb: Optional[str] = None, bundle: Optional[str] = None) -> str:
    """Write ``out``: a copy of ``rootfs`` with the package, the enabled units and the bundle."""
    if os.path.abspath(rootfs) == os.path.abspath(out):
        raise ImageError(f"--out {out} is the input image: write the customised copy to another file")
    check_ext4(rootfs)
    tmp_out = out + ".partial"
    with tempfile.TemporaryDirectory(prefix="edgepose-image-") as work:
        if deb is None:
            deb = build_deb.build(os.path.join(work, "dist"))
        stage = os.path.join(work, "root")
        entries = package_entries(deb, stage) + enable_entries()
        entries += dpkg_entries(rootfs, deb, stage, work)
        if bundle is not None:
            entries += bundle_entries(bundle)
        subprocess.run(["cp", "--sparse=always", rootfs, tmp_out], check=True)
        try:
            write_entries(tmp_out, entries)
            check_ext4(tmp_out)
        except BaseException:
            os.unlink(tmp_out)
            raise
    os.replace(tmp_out, out)
    return out


def main(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rootfs", required=True, help="Mendel root file system image (raw ext4)")
    parser.add_argument("--out", required=True, help="the customised copy to write")
    parser.add_argument("--deb", help="edgepose .deb to install (default: build one from this checkout)")
    parser.add_argument("--bundle", help="this board's provisioning bundle (from `edgepose provision`)")
    args = parser.parse_args(argv)
    try:
        print(customise(args.rootfs, args.out, args.deb, args.bundle))
    except (ImageError, build_deb.BuildError) as exc:
        print(f"flash_image: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
