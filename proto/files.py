"""Crash-safe file replacement and text hashes, shared by the sensor's config agent and the fleet."""
import glob
import hashlib
import os
import tempfile


def write_atomic(path: str, data: bytes, mode: int = 0o640) -> None:
    """Replace `path` by `data` so that a crash at any moment leaves either the old or the new file.

    A temp file in the same folder (so the rename stays on one file system) with its final mode, fsync,
    rename over the target, then fsync the folder so that the rename itself is on disk.
    """
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(dir=folder, prefix="." + os.path.basename(path) + ".")
    try:
        os.fchmod(fd, mode)
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.rename(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    dir_fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def remove_stale_temps(path: str) -> None:
    """Delete temp files a killed `write_atomic` of `path` left behind (never `path` itself)."""
    folder, name = os.path.split(os.path.abspath(path))
    for stale in glob.glob(os.path.join(folder, "." + glob.escape(name) + ".*")):
        try:
            os.unlink(stale)
        except OSError:
            pass


def text_sha256(text: str) -> str:
    """Hex sha256 of the UTF-8 text (the hash of a config in hellos, offers and acks)."""
    return hashlib.sha256(text.encode("utf-8")).hexdigest()
