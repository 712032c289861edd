"""``python -m agents --id I [SCENARIO]``: one robot process (same as ``formation agent``)."""

from agents.node import cli

cli()
