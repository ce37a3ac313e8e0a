"""Allow-lists per role: folders of public key files whose names are the identities the keys are bound to.

The backend's `security.allowed_keys_dir` is laid out by role::

    ALLOWED/sensors/ID.key       a sensor: sends frames as sensor ID only, reads feedback topic ID only
    ALLOWED/consumers/NAME.key   a consumer (view, record): reads the skeletons and every feedback topic

The fleet's `STATE/allowed` has the same layout with its own roles::

    STATE/allowed/sensors/ID.key      a sensor: speaks to the fleet for sensor ID only
    STATE/allowed/admins/NAME.key     an operator: push, status, rollback

A file's name (without `.key`) is the identity the ZAP handler gives the
connection as its User-Id, so `cam1.key` in `sensors/` is sensor `cam1` and nothing else. `edgepose keys
allow` and `edgepose provision` write these files; removing one revokes the key while the server runs.
"""
import logging
import os
from typing import Dict, List, Optional, Tuple

from edgepose.proto import keys

log = logging.getLogger(__name__)

SENSORS, CONSUMERS, ADMINS = keys.ROLE_FOLDERS
BACKEND_ROLES = keys.BACKEND_ROLE_FOLDERS
FLEET_ROLES = (SENSORS, ADMINS)
# ZAP domain of each backend socket -> the roles it admits, first match wins.
BACKEND_DOMAINS = {"frames": (SENSORS,), "feedback": (SENSORS, CONSUMERS), "skeletons": (CONSUMERS,)}

# role -> {Z85 public key: identity}
Keys = Dict[str, Dict[str, str]]
# A folder's state for change detection: sorted (file name, mtime_ns, size).
Signature = Tuple[Tuple[str, int, int], ...]


def role_folders(allowed_dir: str, roles: Tuple[str, ...] = BACKEND_ROLES,
                 old_admins_dir: Optional[str] = None) -> Dict[str, str]:
    """{role: ALLOWED/role} of a role-laid-out allow-list; KeyFileError with the fix for the layout of before
    (key files directly in `allowed_dir`; for the fleet also operators' keys in `old_admins_dir`, its separate
    folder of before) or a missing folder."""
    migrate = "edgepose keys migrate %s" % allowed_dir + (" --admins %s" % old_admins_dir if old_admins_dir else "")
    old_admins = signature(old_admins_dir) if old_admins_dir else ()
    if old_admins:
        raise keys.KeyFileError(
            "%s holds %d operator key file(s) (%s): that is the fleet's layout before roles; operators' keys now live "
            "in %s. Run `%s` (the keys directly in %s become sensors')"
            % (old_admins_dir, len(old_admins), ", ".join(n for n, _, _ in old_admins[:3]),
               os.path.join(allowed_dir, ADMINS), migrate, allowed_dir))
    if not os.path.isdir(allowed_dir):
        raise keys.KeyFileError("allow-list folder %s %s: create %s with the clients' NAME.key "
                                "files (`edgepose keys allow ROLE NAME KEY --dir %s`)"
                                % (allowed_dir, not_a_folder(allowed_dir),
                                   " and ".join(os.path.join(allowed_dir, r) for r in roles), allowed_dir))
    flat = sorted(n for n in os.listdir(allowed_dir) if n.endswith(keys.PUBLIC_SUFFIX))
    if flat:
        raise keys.KeyFileError(
            "allow-list folder %s holds %d key file(s) directly (%s): that is the layout before roles; keys now "
            "live in one folder per role (%s). Run `%s` (every key becomes a sensor's%s)"
            % (allowed_dir, len(flat), ", ".join(flat[:3]) + (", ..." if len(flat) > 3 else ""),
               ", ".join(r + "/" for r in roles), migrate,
               "; add --consumer NAME for each viewer or recorder key" if CONSUMERS in roles else ""))
    return {role: os.path.join(allowed_dir, role) for role in roles}


def signature(folder: str) -> Signature:
    """What changes when a key file is added, removed, renamed or rewritten (empty for a missing folder)."""
    try:
        names = sorted(os.listdir(folder))
    except OSError:
        return ()
    out: List[Tuple[str, int, int]] = []
    for name in names:
        if name.endswith(keys.PUBLIC_SUFFIX):
            try:
                info = os.stat(os.path.join(folder, name))
            except OSError:
                continue
            out.append((name, info.st_mtime_ns, info.st_size))
    return tuple(out)


def load_folder(folder: str, role: str) -> Dict[str, str]:
    """{Z85 public key: identity} of the `.key` files in `folder`. A damaged file is skipped with a warning;
    a key filed under two names is admitted under neither (which one would it be?)."""
    found: Dict[str, List[str]] = {}
    for name, _, _ in signature(folder):
        path = os.path.join(folder, name)
        try:
            public = keys.load_public_key(path).decode("ascii")
        except keys.KeyFileError as exc:
            log.warning("%s key skipped: %s", role, exc)
            continue
        found.setdefault(public, []).append(name[:-len(keys.PUBLIC_SUFFIX)])
    out = {}
    for public, names in found.items():
        if len(names) > 1:
            log.warning("%s: one key is filed as %s in %s: admitted as neither; keep one file per key",
                        role, ", ".join(names), folder)
        else:
            out[public] = names[0]
    return out


def identity(loaded: Keys, roles: Tuple[str, ...], public: str) -> Optional[Tuple[str, str]]:
    """(role, identity) of `public` under the first of `roles` that lists it, or None."""
    for role in roles:
        name = loaded.get(role, {}).get(public)
        if name is not None:
            return role, name
    return None


def not_a_folder(path: str) -> str:
    """Why `path` is no folder: it is a file, or it is not there."""
    return "is a file, not a folder" if os.path.exists(path) else "does not exist"
