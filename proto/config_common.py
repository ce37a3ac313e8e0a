"""Config entries the sensor's, the backend's and the zones merger's schemas share, defined once: the logging
section and the security mode."""
from typing import Dict

from .config_schema import Field, choice, number


def logging_section() -> Dict[str, Field]:
    """The `logging` section: the log level and the interval of the statistics lines."""
    return {
        "level": Field("INFO", choice("DEBUG", "INFO", "WARNING", "ERROR"), "log level"),
        "interval_s": Field(5.0, number(0, 3600, low_open=True), "seconds between statistics lines"),
    }


SECURITY_MODE = Field("curve", choice("curve", "plain"), "curve: encrypted, keys checked; plain: lab bench only (warns)")
