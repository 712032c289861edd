"""``python -m agents --id I [SCENARIO]``: one robot process (same as ``formation agent``). Floor 4."""

from agents.node import cli

cli()
