"""edgepose.sim."""
