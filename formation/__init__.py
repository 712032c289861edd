"""The application (floor 5): the ``formation`` command and everything it runs, in rooms ranked so imports go down.

Each room is a sub-package whose docstring says what it holds and what it may
import; ``pyproject.toml`` ``[tool.importlinter]`` checks the ranks (``lint-imports``).
From the bottom:

1. :mod:`formation.results` (a run's trace, metrics, figures, fault windows and
   their impact, the FDI report, replay of a recording, run directories),
   :mod:`formation.faults` (the fault desk), :mod:`formation.deploy` (image,
   compose files, stacks, the docker backend, certificates), and
   :mod:`formation.progress` (the progress line);
2. :mod:`formation.sim` (the reference simulator), :mod:`formation.foxglove`
   (the Foxglove channels, exported and live), :mod:`formation.panel` (the
   operator's panel: client, commands, terminal UI);
3. :mod:`formation.runtime` (``formation run``: the orchestrator);
4. :mod:`formation.studies` (sweeps and calibration);
5. :mod:`formation.cli` (the click commands), run by ``python -m formation``.

Rooms on one rank do not import each other. Every room may import the floors
below the application (``agents``, ``world``, ``topology``, ``experiment``, ``bus``).
"""
