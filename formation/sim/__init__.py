"""The reference simulator (``simulator``): the whole closed loop of N robots in one process.

Floor 5 (the application), second rank of ``formation/``. May import: floors
1-3 and :mod:`formation.results`; not :mod:`formation.foxglove` nor
:mod:`formation.panel` (same rank), nothing above.
"""
