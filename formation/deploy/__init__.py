"""Deployment: the image, compose files and stacks, the docker backend (``containers``), certificates (``certs``).

Floor 5 (the application), lowest rank of ``formation/``. May import: floors
1-3 (agents, world, topology, experiment, bus); no other room of ``formation/``.
"""
