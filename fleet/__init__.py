"""The fleet endpoint: desired sensor configs, offers, acks and status (`edgepose fleet serve`)."""
