"""The network frame: zenoh configuration and key space, and the service frame every process runs in."""
