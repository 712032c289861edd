"""``python -m world [SCENARIO]``: the world process (same as ``formation world``). Floor 4."""

from world.node import cli

cli()
