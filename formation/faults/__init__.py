"""The faults of a live run: the fault desk (``desk``), the one owner of what is applied and when; the fault
sentences (``texts``); ``DIR/faults.jsonl`` read back (``log``).

Floor 5 (the application), lowest rank of ``formation/``. May import: floors
1-3 (agents, world, topology, experiment, bus); no other room of ``formation/``.
"""
