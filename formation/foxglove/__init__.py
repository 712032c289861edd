"""Foxglove: a run's channels exported to ``foxglove.mcap`` and checked, and the live view.

``channels`` (topics, JSON schemas, message encoders), ``scene`` (the 3-D
scene's entities), ``export`` (a run or sim directory to ``foxglove.mcap``;
it also names what the others define, for its callers), ``check`` (a file read
back and decoded), ``preview`` (``export --png``'s picture) and ``live`` (the
WebSocket view of a running team).

Floor 5 (the application), second rank of ``formation/``. May import: floors
1-3, :mod:`formation.results` and :mod:`formation.faults`; not
:mod:`formation.sim` nor :mod:`formation.panel` (same rank), nothing above.
"""
