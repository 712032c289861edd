"""The application (floor 5): the `formation` CLI, orchestrator, reference simulator, metrics, figures, replay."""
