"""``formation run``: the orchestrator (``orchestrator``) that spawns, supervises and records a run.

Floor 5 (the application), third rank of ``formation/``. May import: floors
1-3 and the rooms below it (:mod:`formation.results`, :mod:`formation.faults`,
:mod:`formation.deploy`, :mod:`formation.sim`, :mod:`formation.foxglove`,
:mod:`formation.panel`); not :mod:`formation.studies` nor :mod:`formation.cli`.
"""
