"""The world (floor 1, pure) and the world process (floor 4, ``world.node``).

pymunk bodies, low-level motion control and sensing are pure; ``node`` is the
one module here that touches Zenoh.
"""
