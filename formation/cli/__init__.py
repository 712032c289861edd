"""The ``formation`` command line (``commands``); :func:`main` is the console script and ``python -m formation``.

Floor 5 (the application), the top rank of ``formation/``: may import every
room of ``formation/`` and floors 1-4; nothing imports it but ``formation.__main__``.
"""

from formation.cli.commands import main

__all__ = ["main"]
