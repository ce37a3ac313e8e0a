"""edgepose.backend."""
