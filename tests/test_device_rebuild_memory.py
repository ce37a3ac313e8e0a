"""An in-process pipeline rebuild (a live config apply, `app.rebuild_pipeline`) frees the old pipeline: with the
real models on the CPU and a real frame through every pipeline, the old interpreters are gone as soon as the
rebuild returns, and neither the stage objects nor the process's threads (native ones included) grow over
rebuilds. A build that fails leaves the running pipeline in place. `edgepose bench rebuild` prints it."""
import json
import os
import platform
import subprocess
import sys
import weakref

import helpers_devapp as devapp
import helpers_device_media as media
import pytest
from edgepose.device import app, rebuild_bench
from edgepose.device.memory import process_figures, release_freed_memory
from edgepose.device.runtime import ModelError
from edgepose.proto.config_schema import defaults
from edgepose.proto.config_sensor import SENSOR_SCHEMA


@pytest.fixture(scope="module")
def setup():
    config = defaults(SENSOR_SCHEMA)
    config["models"] = devapp.models_config()
    image = media.video_frame(media.media("vtest.avi"), 530)
    return config, app.model_stages(config["models"], "cpu"), image


def test_rebuilds_free_the_old_interpreters_and_grow_no_objects_or_threads(setup):
    config, make_stages, image = setup
    slot = [app.pipeline_factory(config)(*make_stages())]
    slot[0].process(image, 0)
    counts = []
    for rebuild in range(1, 7):
        old = slot[0]
        gone = [weakref.ref(obj) for obj in (old, old.detector.model, old.pose.posenet.model, old.tracker)]
        del old
        app.rebuild_pipeline(slot, config, make_stages)
        assert [ref() for ref in gone] == [None] * 4  # freed when the rebuild returns
        message, _ = slot[0].process(image, rebuild * 10 ** 8)
        assert message.seq == rebuild and len(message.persons.ids) > 0  # the new pipeline works, counts on
        counts.append((rebuild_bench.alive(), process_figures()["threads"]))
    assert counts[0][0]["Interpreter"] == 2 and counts[0][0]["Model"] == 2
    assert all(count == counts[0] for count in counts)


def test_the_sensor_loop_keeps_no_old_stages_across_rebuilds():
    """The real loop (`app.run_sensor`) rebuilding on every poll (`rebuild_bench`, with the real models)."""
    figures = rebuild_bench.bench_rebuild(os.path.dirname(devapp.models_config()["pose"]["cpu"]),
                                          media.media("vtest.avi"), count=5, checkpoints=range(6))
    after = [figures["after"][str(rebuilds)] for rebuilds in range(6)]
    assert figures["frames"] == 7 and len(after) == 6
    assert all(stage["Interpreter"] == 2 and stage["Model"] == 2 and stage["SensorPipeline"] == 1
               for stage in after), after  # the running pipeline's only
    assert all(stage["threads"] == after[0]["threads"] for stage in after), after  # no thread growth


def test_a_failed_build_leaves_the_running_pipeline(setup):
    config, make_stages, image = setup
    slot = [app.pipeline_factory(config)(*make_stages())]
    running = slot[0]

    def broken():
        raise ModelError("models.pose: no such file")
    with pytest.raises(ModelError):
        app.rebuild_pipeline(slot, config, broken)
    assert slot[0] is running and slot[0].process(image, 0)[0].seq == 0


def test_release_trims_with_glibc_and_reports_figures():
    if platform.libc_ver()[0] != "glibc":
        pytest.skip("malloc_trim is glibc's (the board's Mendel Linux has it)")
    assert release_freed_memory()
    figures = process_figures()
    assert figures["rss_mb"] > 10 and figures["threads"] >= 1


def test_bench_rebuild_prints_the_figures(tmp_path):
    models = os.path.dirname(devapp.models_config()["pose"]["cpu"])
    result = subprocess.run([sys.executable, "-m", "edgepose.cli", "bench", "rebuild", "--count", "3", "--json",
                             "--models", models, "--video", media.media("vtest.avi")],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    figures = json.loads(result.stdout)
    assert sorted(figures["after"], key=int) == ["0", "1", "3"]
    assert all(stage["Model"] == 2 and stage["rss_mb"] > 0 for stage in figures["after"].values())
    empty = subprocess.run([sys.executable, "-m", "edgepose.cli", "bench", "rebuild", "--count", "1",
                            "--models", str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert empty.returncode == 2 and "edgepose models fetch" in empty.stderr
