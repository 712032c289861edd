"""The experiment (floor 2): the scenario schema and loader, and the built-in scenarios."""
