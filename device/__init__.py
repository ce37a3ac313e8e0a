"""edgepose.device."""
