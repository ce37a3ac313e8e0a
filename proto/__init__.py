"""edgepose.proto."""
