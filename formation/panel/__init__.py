"""The operator's panel: the client of a run (``client``), its commands (``commands``), the terminal UI (``tui``).

Floor 5 (the application), second rank of ``formation/``. May import: floors
1-3, :mod:`formation.faults` and :mod:`formation.deploy`; not
:mod:`formation.sim` nor :mod:`formation.foxglove` (same rank), nothing above.
"""
