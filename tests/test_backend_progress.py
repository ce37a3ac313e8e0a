"""Progress lines: ETA from the pace so far, a line per tenth (or per interval) when not on a terminal."""
import io

from edgepose.backend.progress import Progress


class Clock:
    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now


def test_lines_per_tenth_with_eta_off_a_terminal():
    out, clock = io.StringIO(), Clock()
    progress = Progress("replay", stream=out, clock=clock, interval_s=1e9)
    for done in range(0, 101):
        progress(done, 100)
        clock.now += 0.5                     # 0.5 s per step: 50 s in all
    lines = out.getvalue().splitlines()
    assert len(lines) == 11                  # 0 %, 10 %, ..., 90 %, and done
    assert lines[5] == "replay: 50/100 (50 %) ETA 0:25"
    assert lines[-1] == "replay: 100/100 (100 %) done in 0:50"


def test_a_slow_step_still_reports_every_interval():
    out, clock = io.StringIO(), Clock()
    progress = Progress("fit", stream=out, clock=clock, interval_s=10.0)
    for done in range(0, 5):
        progress(done, 1000)
        clock.now += 11.0
    assert len(out.getvalue().splitlines()) == 5
