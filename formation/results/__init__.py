"""What a run or a simulation leaves: its trace, error metrics, figures, fault windows, FDI report, run directory.

Floor 5 (the application), the lowest rank of ``formation/``: ``trace`` (the
:class:`~formation.results.trace.Trace` and ``summary.json``), ``metrics``,
``figures``, ``recovery`` (the one walk of the fault tables into windows, and what each cost), ``detection`` (the
FDI report), ``replay`` (a recording back into a trace), ``rundir`` (the
``DIR`` of ``formation sim`` / ``run``, and results rebuilt from a recording), ``owner`` (``DIR/.lock``:
nothing writes into a live run's directory) and ``peek`` (a live run's snapshot, drawn elsewhere).

May import: floors 1-3 (agents, world, topology, experiment, bus); no other room
of ``formation/``. Writing results needs no simulator: the fault-free twin's
formation error comes in from the caller (``twin``).
"""
