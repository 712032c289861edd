"""Studies over many runs: sweeps of seeds and settings (``sweep``), FDI calibration (``calibrate``).

Floor 5 (the application), fourth rank of ``formation/``. May import: floors
1-3 and every room below it (up to :mod:`formation.runtime`); not :mod:`formation.cli`.
"""
