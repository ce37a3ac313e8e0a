"""Is the board's clock synchronised? chrony's answer before the first capture stamp, and while running.

Capture stamps from different boards only line up when every board's clock follows the backend's
(chrony, `chrony-server.conf`); a board that starts stamping before chrony synchronised, or that chrony
steps later (`makestep`), sends stamps the backend's sync turns into dropped frames. `ClockWatch` asks
`chronyc -c tracking` (CSV: reference id, name, stratum, ref time, system time, ..., leap status), waits a
bounded time for sync at start-up, and counts the frames stamped while unsynchronised.
"""

import logging
import subprocess
import time
from typing import Callable, List, NamedTuple, Optional

log = logging.getLogger(__name__)

TRACKING_FIELDS = 14      # chronyc -c tracking: one CSV line of 14 fields (chrony 2.x to 4.x)
UNSYNCHRONISED = "Not synchronised"


class ClockState(NamedTuple):
    """One reading: synced (chrony has a source and the offset is within the bound), the offset of the
    system clock from NTP time in ms (chrony's "System time": positive when the clock is slow), the
    source, and why it is not synced (None when synced)."""
    synced: bool
    offset_ms: Optional[float]
    source: str
    problem: Optional[str]

    def describe(self) -> str:
        offset = "?" if self.offset_ms is None else "%+.3f ms" % self.offset_ms
        if self.synced:
            return "clock synced to %s, offset %s" % (self.source, offset)
        return "clock NOT synced (%s), offset %s" % (self.problem, offset)


def parse_tracking(text: str, max_offset_ms: float) -> ClockState:
    """The state in `chronyc -c tracking` output; a line that is not chrony's CSV is an unsynced state
    naming what came instead."""
    line = text.strip().splitlines()[-1] if text.strip() else ""
    fields = line.split(",")
    if len(fields) != TRACKING_FIELDS:
        return ClockState(False, None, "", "chronyc tracking gave %r, expected %d CSV fields"
                          % (line[:80], TRACKING_FIELDS))
    try:
        offset_ms = float(fields[4]) * 1e3
    except ValueError:
        return ClockState(False, None, "", "chronyc tracking system time %r is not a number" % fields[4])
    source = fields[1] or fields[0]
    if fields[13] == UNSYNCHRONISED or fields[2] == "0":
        return ClockState(False, offset_ms, source, "chrony has no synchronised source yet")
    if abs(offset_ms) > max_offset_ms:
        return ClockState(False, offset_ms, source, "offset beyond clock.max_offset_ms %g" % max_offset_ms)
    return ClockState(True, offset_ms, source, None)


class ClockWatch:
    """Reads chrony's state (`refresh`), waits for sync (`wait_for_sync`) and counts unsynced frames.

    `chronyc` is the command (PATH lookup); a missing chronyc or daemon reads as unsynced, never as an
    error: the sensor runs either way and says so.
    """

    def __init__(self, wait_sync_s: float = 60.0, max_offset_ms: float = 5.0, poll_s: float = 1.0,
                 chronyc: str = "chronyc") -> None:
        self.wait_sync_s, self.max_offset_ms, self.poll_s = wait_sync_s, max_offset_ms, poll_s
        self._command: List[str] = [chronyc, "-c", "tracking"]
        self.state = ClockState(False, None, "", "not asked yet")
        self.unsynced_frames = 0

    def refresh(self) -> ClockState:
        try:
            done = subprocess.run(self._command, capture_output=True, timeout=5, check=False)
        except (OSError, subprocess.TimeoutExpired) as exc:
            state = ClockState(False, None, "", "cannot run %s: %s" % (self._command[0], exc))
        else:
            text = done.stdout.decode("utf-8", "replace")
            if done.returncode != 0:
                error = (done.stderr.decode("utf-8", "replace") or text).strip()[:120]
                state = ClockState(False, None, "", "chronyc exit %d: %s" % (done.returncode, error))
            else:
                state = parse_tracking(text, self.max_offset_ms)
        if state.synced != self.state.synced:
            (log.info if state.synced else log.warning)("%s", state.describe())
        self.state = state
        return state

    def wait_for_sync(self, report: Callable[[str], object] = log.info) -> ClockState:
        """Poll chrony until synced or `wait_sync_s` passed since its first answer (0: one look, no wait);
        `report` gets each waiting line (the systemd STATUS). Returns the last state, synced or not.
        The wait counts from the first answer so that a chronyc slow to start (a loaded board) cannot use it
        up: a wait > 0 that starts unsynced always reports and looks again."""
        state = self.refresh()
        deadline = time.monotonic() + self.wait_sync_s
        while not state.synced and time.monotonic() < deadline:
            report("waiting up to %gs for the clock: %s" % (self.wait_sync_s, state.describe()))
            time.sleep(self.poll_s)
            state = self.refresh()
        if not state.synced:
            log.warning("starting with an unsynchronised clock (clock.wait_sync_s %g): %s; frames stamped "
                        "now are counted as unsynced_frames", self.wait_sync_s, state.describe())
        return state

    def frame_stamped(self) -> None:
        """Count a frame stamped in the current state (unsynced ones are the ones counted)."""
        if not self.state.synced:
            self.unsynced_frames += 1
