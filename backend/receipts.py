"""Which sensors' frames the backend took, by config version: published for the fleet (`RECEIPTS_TOPIC` on the
skeletons socket), which judges a new config's sender health by it and shows the receipt rate in its status."""
import time
from typing import Dict, Iterable, Tuple

from edgepose.proto import edgepose_pb2 as pb
from edgepose.proto.wire import Frame2D

MAX_SENSORS = 1024   # sensors tracked; frames of ids beyond are not receipted (they are not calibrated anyway)
RECEIPT_INTERVAL_S = 1.0   # how often the service publishes the book: well inside any fleet.health_timeout_s


class ReceiptBook:
    """Per sensor: the config version of its newest frame taken, how many frames under that version, when."""

    def __init__(self) -> None:
        self._book: Dict[str, Tuple[int, int, int]] = {}   # sensor id -> (config version, frames, last ns)

    def count(self, frames: Iterable[Frame2D], now_ns: int) -> None:
        for frame in frames:
            entry = self._book.get(frame.sensor_id)
            if entry is None and len(self._book) >= MAX_SENSORS:
                continue
            same = entry is not None and entry[0] == frame.config_version
            self._book[frame.sensor_id] = (frame.config_version, entry[1] + 1 if same else 1, now_ns)

    def payload(self, now_ns: int = 0) -> bytes:
        """The BackendReceipts message of every sensor so far."""
        message = pb.BackendReceipts(time_ns=now_ns or time.time_ns())
        for sensor_id, (version, frames, last_ns) in sorted(self._book.items()):
            message.sensors.add(sensor_id=sensor_id, config_version=version, frames=frames, last_ns=last_ns)
        return message.SerializeToString()
