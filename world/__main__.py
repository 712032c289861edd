"""``python -m world [SCENARIO]``: the world process (same as ``formation world``). Floor 4."""

from bus.node import clean_warnings
from world.node import cli

with clean_warnings():  # a warning in its log is one line, as every formation command prints it
    cli()
