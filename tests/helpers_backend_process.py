"""`edgepose backend run` as a subprocess with CURVE on, for tests of the real service: the site's backend key
(tests/helpers_fleet.Site), its allow-list on disk in the role layout (re-read every `reload_s`), a ring rig
calibrated as cam1..camN, loopback ports. Its log lines are collected; `wait_log` waits for one (the service's
own report of an event)."""
import os
import re
import subprocess
import textwrap
import threading
import time

from edgepose.backend.synthetic import ring_rig
from edgepose.proto.calibration import save_calibration
from helpers_fleet import Site, free_port, start_logged

LOG_INTERVAL_S = 0.5


class BackendProcess:
    """The backend service of `site`; `frames_port`, `feedback_port`, `skeletons_port` as a sensor config wants."""

    def __init__(self, site: Site, cameras: int = 2, reload_s: float = 0.2):
        self.rig = ring_rig(cameras)
        folder = os.path.join(site.root, "backend")
        calibration = os.path.join(folder, "rig.yaml")
        save_calibration(calibration, self.rig)
        self.frames_port, self.feedback_port, self.skeletons_port = free_port(), free_port(), free_port()
        self.config = os.path.join(folder, "backend.yaml")
        with open(self.config, "w") as handle:
            handle.write(textwrap.dedent("""\
                calibration: {calibration}
                endpoints: {{frames: "tcp://127.0.0.1:{frames}", feedback: "tcp://127.0.0.1:{feedback}",
                             skeletons: "tcp://127.0.0.1:{skeletons}"}}
                logging: {{interval_s: {interval}}}
                security: {{mode: curve, secret_key: {secret}, allowed_keys_dir: {allowed},
                            allowed_keys_reload_s: {reload_s}}}
                """).format(calibration=calibration, frames=self.frames_port, feedback=self.feedback_port,
                            skeletons=self.skeletons_port, interval=LOG_INTERVAL_S, secret=site.secret("backend"),
                            allowed=site.backend_allowed(), reload_s=reload_s))
        self.process, self.log = start_logged(["backend", "run", "--config", self.config], "frames on")
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def endpoint(self, name: str) -> str:
        return "tcp://127.0.0.1:%d" % getattr(self, name + "_port")

    def _read(self):
        for line in self.process.stderr:
            self.log.append(line)

    def wait_log(self, pattern: str, since: int = 0, timeout: float = 30.0, tend=None):
        """The first match of `pattern` in the log lines from index `since` on (calling `tend()` meanwhile),
        else fail with the log's tail."""
        regex = re.compile(pattern)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for line in self.log[since:]:
                match = regex.search(line)
                if match:
                    return match
            assert self.process.poll() is None, "".join(self.log[-30:])
            if tend is not None:
                tend()
            time.sleep(0.05)
        raise AssertionError("the backend never logged %r:\n%s" % (pattern, "".join(self.log[-30:])))

    def stop(self) -> str:
        """SIGTERM, wait; the whole log."""
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(20)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        self._reader.join(5)
        return "".join(self.log)
