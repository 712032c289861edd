"""Communication graphs, link-state schedules, generators and counter-based random numbers (floor 1, pure)."""
