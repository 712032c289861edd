"""Scenario files, the reference simulator, metrics, figures and the `formation` CLI."""
