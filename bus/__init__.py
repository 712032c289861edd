"""The communication contract and plumbing (floor 3).

The contract (what crosses the network):

- :mod:`bus.keys`: every Zenoh key expression, built here and nowhere else;
- :mod:`bus.wire`: the wire format of every message (a package, one module per message family);
- :mod:`bus.security`: secure mode's certificates and access-control lists.

The plumbing (how a process uses it):

- :mod:`bus.net`: the Zenoh session options and their command-line flags, shared by every process;
- :mod:`bus.mailbox`: where the Zenoh callbacks put what they receive, and step-indexed buffers;
- :mod:`bus.liveliness`: liveliness tokens as a set that waits (the start-up handshake, presence);
- :mod:`bus.node`: the node base, one lifecycle for the robot and the world processes, with
  :mod:`bus.options` (what a node is given, in Python and on the command line),
  :mod:`bus.bootstrap` (its scenario and access list before it exists) and
  :mod:`bus.process` (how a process ends, its parent watch, priority, report and log);
- :mod:`bus.lockstep`: the lockstep wait at a step, with its re-queries;
- :mod:`bus.query`: query rounds (started and polled without waiting) and blocking asks, with their replies;
- :mod:`bus.procstat`: ``/proc`` read without psutil (a process's stat and command line, the machine's CPU counters);
- :mod:`bus.overload`: whether a real-time loop keeps its periods;
- :mod:`bus.phases`: where a real-time loop's period goes (opt-in CPU time per phase);
- :mod:`bus.feed`: the newest message of a few keys, subscribed only while someone looks;
- :mod:`bus.recording`: the MCAP recorder and reader;
- :mod:`bus.records`: every process's local record of what it publishes, merged at the end.

It may import the standard library, Zenoh, msgpack, click, numpy, mcap and the floors below it (the
pure maths and ``experiment``; today only ``experiment.scenario``).
"""
