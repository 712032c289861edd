"""Built-in scenario files (floor 2 data)."""
