"""The warm-up compiles every kernel of the pipeline's step: a real step after it compiles nothing more."""
import subprocess
import sys

SCRIPT = r"""
import importlib, pkgutil
import numpy as np
from numba.core.registry import CPUDispatcher
import edgepose.backend as backend
from edgepose.backend.pipeline import Pipeline
from edgepose.backend.sync import FrameSet
from edgepose.backend.synthetic import frame_set, ring_rig, walking_persons
from edgepose.backend.warmup import warm_up

def compiled():
    modules = [importlib.import_module("edgepose.backend." + m.name) for m in pkgutil.iter_modules(backend.__path__)]
    return {(m.__name__, name): len(obj.signatures) for m in modules for name, obj in vars(m).items()
            if isinstance(obj, CPUDispatcher)}

seconds = warm_up(lambda rig: Pipeline(rig), 5)
before = compiled()
rig = ring_rig(7, radius_m=6.0)                      # another rig, persons and step count than the warm-up's
truth = walking_persons(3, 12, seed=3)
pipeline = Pipeline(rig)
published = 0
for k in range(12):
    capture = 10 ** 18 + k * 33_333_333
    result = pipeline.step(FrameSet(capture, frame_set(rig, truth[k], capture, k, rng=np.random.RandomState(k))),
                           now_ns=capture + 50_000_000)
    published = len(result.skeletons.ids)
new = {key: count for key, count in compiled().items() if count > before.get(key, 0)}
print(seconds > 0, published, sorted(new))
"""


def test_a_step_after_the_warm_up_compiles_nothing_new():
    done = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=170)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split("\n")[0] == "True 3 []", done.stdout


def test_the_cache_counts_as_warm_only_with_the_fusion_kernels_in_it(tmp_path, monkeypatch):
    """A cache that holds other kernels only (what a replay's reader process compiled first) is cold for the
    pipeline: the warm-up still says it compiles."""
    import numba
    from edgepose.backend.warmup import kernels_cached

    monkeypatch.setattr(numba.config, "CACHE_DIR", str(tmp_path))
    folder = tmp_path / "backend_0123"
    folder.mkdir()
    (folder / "camera_kernels.undistort-40.py311.nbi").write_bytes(b"")
    assert not kernels_cached()
    (folder / "association._associate-324.py311.nbi").write_bytes(b"")
    assert kernels_cached()
