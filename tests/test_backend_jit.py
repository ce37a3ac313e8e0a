"""The kernels' disk cache: under NUMBA_CACHE_DIR, in a folder keyed by the kernel modules' sources."""
import os
import subprocess
import sys
from pathlib import Path

from edgepose.backend import jit

CALL_ONE_KERNEL = (
    "import numpy as np\n"
    "from edgepose.backend import camera_kernels, jit\n"
    "print(jit._cache_dir())\n"
    "print(camera_kernels.distortion(0.1, 0.2, np.zeros(5))[0])\n"
)


def _run(env_update):
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "XDG_CACHE_HOME")}
    env.update(env_update)
    done = subprocess.run([sys.executable, "-c", CALL_ONE_KERNEL], env=env, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    folder, value = done.stdout.split()
    return Path(folder), float(value)


def test_compiled_code_is_cached_under_numba_cache_dir_keyed_by_the_sources(tmp_path):
    folder, value = _run({"NUMBA_CACHE_DIR": str(tmp_path)})
    assert value == 0.1                                          # no distortion: the point itself
    assert folder.parent == tmp_path and folder.name == jit._sources_digest()
    assert list(folder.rglob("*.nbi")) and list(folder.rglob("*.nbc"))


def test_without_numba_cache_dir_the_cache_is_the_users(tmp_path):
    folder, _ = _run({"XDG_CACHE_HOME": str(tmp_path)})
    assert folder == tmp_path / "edgepose" / "numba" / jit._sources_digest()
    assert list(folder.rglob("*.nbi"))
