"""Build ``benchmarks/_kernel_cy.pyx`` (``bare.py --work cy``) into a scratch directory: a prototype's build.

Not the package build and not a script that prints a table::

    python -m benchmarks._kernel_build /tmp/kernel-cy     # then BARE_KERNEL_DIR=/tmp/kernel-cy for --work cy

Needs Cython (``pip install cython``) and the machine's C compiler. ``-ffp-contract=off``: a fused multiply-add
would round once where numpy rounds twice, and the bits would differ from ``--work core``'s.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

SOURCE = Path(__file__).resolve().parent / "_kernel_cy.pyx"
MODULE = "_kernel_cy"
FLAGS = ["-O2", "-ffp-contract=off"]


def build(out: Path) -> Path:
    """Compile the extension into ``out`` (created); the directory to put on ``sys.path``."""
    from Cython.Build import cythonize
    from setuptools import Extension
    from setuptools.dist import Distribution

    out.mkdir(parents=True, exist_ok=True)
    src = out / f"{MODULE}.pyx"
    shutil.copyfile(SOURCE, src)
    ext = Extension(MODULE, [str(src)], extra_compile_args=FLAGS)
    dist = Distribution({"ext_modules": cythonize([ext], build_dir=str(out / "c"), quiet=True),
                         "script_args": ["build_ext", "--build-lib", str(out), "--build-temp", str(out / "tmp")]})
    dist.parse_command_line()
    dist.run_commands()
    return out


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print("usage: python -m benchmarks._kernel_build DIR", file=sys.stderr)
        return 2
    print(build(Path(argv[0])))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
