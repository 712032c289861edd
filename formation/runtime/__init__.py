"""``formation run``: the orchestrator that spawns, supervises and records a run, split along its seams.

:mod:`~formation.runtime.orchestrator` is the façade (``Orchestrator``, ``run``, ``RunOptions``, ``RunError``,
``describe_partial``) that opens the Zenoh session and runs the monitor loop; it wires the parts, which
share one :class:`~formation.runtime.state.RunState`:

- :mod:`~formation.runtime.children`: spawn, check, supervise, restart and stop the child processes;
- :mod:`~formation.runtime.presence`: alive and done tokens, who is absent, the stall and degraded texts;
- :mod:`~formation.runtime.bridge`: the fault desk's changes to the schedule, the faults log and the
  records; panel requests; the control messages (start, permits);
- :mod:`~formation.runtime.status`: status rounds, the status document and its live errors;
- :mod:`~formation.runtime.overload`: the overload watch and verdict;
- :mod:`~formation.runtime.lifecycle`: the run directory before, the records and results after.

Floor 5 (the application), third rank of ``formation/``. May import: floors
1-3 and the rooms below it (:mod:`formation.results`, :mod:`formation.faults`,
:mod:`formation.deploy`, :mod:`formation.sim`, :mod:`formation.foxglove`,
:mod:`formation.panel`); not :mod:`formation.studies` nor :mod:`formation.cli`.
"""
