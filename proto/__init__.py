"""edgepose.proto: the wire contract, shared by the sensor and the backend."""

__version__ = "0.1.0"   # the release; equal to pyproject.toml [project] version (a test checks)
