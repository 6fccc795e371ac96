"""The command line that starts one of quakeloop's own modules as a child process, isolated from the cwd.

Why: ``python -m pkg.mod`` puts the current directory first on ``sys.path``, so a ``runtime/__init__.py``
planted where the runtime was started would run inside the rig's verifier and telemetry children. ``-I``
(isolated mode: no cwd or script directory on ``sys.path``, no ``PYTHON*`` variables, no user site) closes
that; the bootstrap then puts the directory that holds *this* installed package first, so the child runs
exactly the code its parent runs, wherever it was started.
"""

from __future__ import annotations

import sys
from pathlib import Path

#: the directory that holds the quakeloop packages (core/, runtime/, ...) the parent imported
PACKAGE_ROOT = Path(__file__).resolve().parent.parent

_BOOTSTRAP = ("import runpy, sys; sys.path.insert(0, sys.argv.pop(1)); module = sys.argv.pop(1); "
              "runpy.run_module(module, run_name='__main__', alter_sys=True)")


def module_argv(module: str, *args: str) -> list[str]:
    """argv for ``subprocess.Popen``: run ``module`` as ``__main__`` with ``args`` as its ``sys.argv[1:]``."""
    return [sys.executable, "-I", "-c", _BOOTSTRAP, str(PACKAGE_ROOT), module, *args]
