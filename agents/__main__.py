"""``python -m agents --id I [SCENARIO]``: one robot process (same as ``formation agent``). Floor 4."""

from agents.node import cli
from bus.node import clean_warnings

with clean_warnings():  # a warning in its log is one line, as every formation command prints it
    cli()
