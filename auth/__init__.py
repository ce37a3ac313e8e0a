"""Server-side authentication: who may connect to the backend and fleet sockets, and as what."""
