"""CURVE keypairs as ZeroMQ certificate files, and loaders that refuse unsafe secret keys.

The files use the ZPL format of ``zmq.auth.create_certificates`` (``NAME.key`` holds the public key,
``NAME.key_secret`` both keys), so ``zmq.auth.load_certificate`` and the authenticator's allow-list folder
read them. They are written here rather than with ``create_certificates`` because that writes the secret
with the process umask (often world-readable) and overwrites existing keys; this opens each file with its
final mode (0644 public, 0600 secret) and never replaces a key.
"""

import datetime
import os
import re
import stat
from typing import Optional, Tuple

PUBLIC_SUFFIX = ".key"
SECRET_SUFFIX = ".key_secret"
PUBLIC_MODE = 0o644
SECRET_MODE = 0o600
# An allow-list folder holds one folder per role; a public key filed there as NAME.key is bound to that role
# and identity (`edgepose.auth.allowlist`; the backend's allowed_keys_dir has sensors/ and consumers/).
ROLE_FOLDERS = ("sensors", "consumers", "admins")
BACKEND_ROLE_FOLDERS = ROLE_FOLDERS[:2]

_BANNER = (
    "#   ****  Generated on {} by edgepose (zmq.curve_keypair)  ****\n"
    "#   ZeroMQ CURVE {} Certificate\n"
    "#   {}\n\n"
)


class KeyFileError(ValueError):
    """A key file is missing, malformed or unsafe; the message names the file and the fix."""


_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


def _check_name(name: str) -> str:
    if not _NAME.match(name):
        raise KeyFileError(
            f"key name {name!r} is not a plain file name: use letters, digits, '-', '_' or '.' "
            "(e.g. the sensor id 'cam1' or 'backend')")
    return name


def key_paths(directory: str, name: str) -> Tuple[str, str]:
    """(public, secret) file paths of key ``name`` in ``directory``."""
    base = os.path.join(directory, _check_name(name))
    return base + PUBLIC_SUFFIX, base + SECRET_SUFFIX


def _write_new(path: str, text: str, mode: int) -> None:
    """Create ``path`` with ``mode`` from the start (O_EXCL: never replaces, never a readable window)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    try:
        os.fchmod(fd, mode)  # the umask may have cleared bits of a public key's 0644
        os.write(fd, text.encode("ascii"))
        os.fsync(fd)
    finally:
        os.close(fd)


def _certificate(public: bytes, secret: Optional[bytes]) -> str:
    kind, note = ("Secret", "THIS FILE MUST BE KEPT SECRET: mode 0600") if secret else (
        "Public", "Exchange securely, or use a secure mechanism to verify the contents")
    text = _BANNER.format(datetime.datetime.now(datetime.timezone.utc).isoformat(), kind, note)
    text += 'metadata\ncurve\n    public-key = "{}"\n'.format(public.decode("ascii"))
    if secret:
        text += '    secret-key = "{}"\n'.format(secret.decode("ascii"))
    return text


def generate_keypair(name: str, directory: str) -> Tuple[str, str]:
    """Write a new CURVE keypair ``NAME.key`` (0644) and ``NAME.key_secret`` (0600) into ``directory``.

    Refuses to overwrite an existing key of that name. Returns (public path, secret path).
    """
    import zmq

    public_path, secret_path = key_paths(directory, name)
    for path in (public_path, secret_path):
        if os.path.lexists(path):
            raise KeyFileError(f"{path} already exists: keys are never overwritten; "
                               "remove it first or choose another name")
    os.makedirs(directory, mode=0o755, exist_ok=True)
    public, secret = zmq.curve_keypair()
    _write_new(secret_path, _certificate(public, secret), SECRET_MODE)
    _write_new(public_path, _certificate(public, None), PUBLIC_MODE)
    return public_path, secret_path


def _read_certificate(path: str) -> Tuple[bytes, Optional[bytes]]:
    import zmq.auth

    try:
        public, secret = zmq.auth.load_certificate(path)
    except (OSError, ValueError) as exc:
        raise KeyFileError(f"cannot read key file {path}: {exc} "
                           "(create one with `edgepose keys generate NAME`)") from None
    if len(public) != 40 or (secret is not None and len(secret) != 40):
        raise KeyFileError(f"key file {path} holds a key that is not 40 Z85 characters: the file is damaged; "
                        "generate a new keypair with `edgepose keys generate NAME`")
    return public, secret


def check_secret_mode(path: str) -> None:
    """Refuse a secret key file that group or others may read or write (or that is not a regular file)."""
    try:
        info = os.stat(path)
    except OSError as exc:
        raise KeyFileError(f"cannot read secret key {path}: {exc.strerror}") from None
    if not stat.S_ISREG(info.st_mode):
        raise KeyFileError(f"secret key {path} is not a regular file")
    mode = stat.S_IMODE(info.st_mode)
    if mode & 0o077:
        raise KeyFileError(f"secret key {path} has mode {mode:04o}: group/others can access it; "
                           f"run `chmod 600 {path}` (and consider the key leaked if others could read it)")


def load_secret_key(path: str) -> Tuple[bytes, bytes]:
    """(public, secret) Z85 keys from a ``.key_secret`` file whose mode lets only its owner in."""
    check_secret_mode(path)
    public, secret = _read_certificate(path)
    if secret is None:
        raise KeyFileError(f"{path} holds no secret key: pass the NAME.key_secret file, not NAME.key")
    return public, secret


def load_public_key(path: str) -> bytes:
    """The Z85 public key from a ``.key`` (or ``.key_secret``) certificate file."""
    return _read_certificate(path)[0]
