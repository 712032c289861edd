"""Robot brains (floor 1, pure numpy) and the robot process (floor 4, ``agents.node``).

Tasks, observer, controller, references and avoidance are pure; ``node`` is
the one module here that touches Zenoh.
"""
