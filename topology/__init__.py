"""Communication graphs, schedules, deterministic loss, network keys and wire format."""
