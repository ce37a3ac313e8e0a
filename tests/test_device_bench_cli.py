"""`edgepose bench device --json` as a real subprocess: per-crop figures for 1 and 3 crops, and the CPU fallback."""
import json
import subprocess
import sys


def test_bench_device_json_reports_per_crop_stages(tmp_path):
    result = subprocess.run([sys.executable, "-m", "edgepose.cli", "bench", "device", "--runs", "5", "--json",
                             "--models", str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    figures = json.loads(result.stdout)
    for crops in ("1", "3"):
        stage = figures["per_crop"][crops]
        assert stage["crops"] == int(crops)
        assert all(stage[key] > 0 for key in ("preprocess_ms", "postprocess_ms", "feedback_ms"))
    assert "edgepose models fetch" in figures["cpu_fallback"]["skipped"]   # the empty models folder
