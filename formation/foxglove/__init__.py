"""Foxglove: a run's channels exported to ``foxglove.mcap`` and checked (``export``), and the live view (``live``).

Floor 5 (the application), second rank of ``formation/``. May import: floors
1-3 and :mod:`formation.results`; not :mod:`formation.sim` nor
:mod:`formation.panel` (same rank), nothing above.
"""
