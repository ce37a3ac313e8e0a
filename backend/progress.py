"""Progress of a long command on stderr, with the time left: a bar redrawn in place on a terminal, and on
anything else (a log file, CI, a pipe) a line at every tenth of the work or every `interval_s`, whichever
comes first, so that a command is never silent for long."""
import sys
import time
from typing import Callable, Optional


class Progress:
    """Call it with (done, total) as the work goes; `label` names the command in every line."""

    def __init__(self, label: str, *, stream=None, interval_s: float = 10.0, width: int = 30,
                 clock: Callable[[], float] = time.monotonic):
        self.label, self.stream, self.interval_s, self.width, self.clock = label, stream, interval_s, width, clock
        self._start: Optional[float] = None
        self._last_line = -float("inf")
        self._last_tenth = -1

    def __call__(self, done: int, total: int) -> None:
        stream = self.stream or sys.stderr
        now = self.clock()
        if self._start is None:
            self._start = now
        elapsed = now - self._start
        left = elapsed / done * (total - done) if done > 0 else float("nan")
        eta = "" if left != left else " ETA %s" % _duration(left)
        if stream.isatty():
            filled = self.width * done // max(total, 1)
            stream.write("\r%s [%s%s] %d/%d%s " % (self.label, "#" * filled, "." * (self.width - filled), done,
                                                  total, eta if done < total else " in %s" % _duration(elapsed)))
            if done >= total:
                stream.write("\n")
        else:
            tenth = 10 * done // max(total, 1)
            if done < total and tenth == self._last_tenth and now - self._last_line < self.interval_s:
                return
            self._last_tenth, self._last_line = tenth, now
            stream.write("%s: %d/%d (%d %%)%s\n" % (self.label, done, total, 100 * done // max(total, 1),
                                                    eta if done < total else " done in %s" % _duration(elapsed)))
        stream.flush()


def _duration(seconds: float) -> str:
    seconds = int(round(seconds))
    return "%d:%02d" % divmod(seconds, 60) if seconds < 3600 else "%d:%02d:%02d" % (seconds // 3600, seconds // 60 % 60,
                                                                                    seconds % 60)
