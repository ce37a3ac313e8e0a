"""edgepose.cli."""
