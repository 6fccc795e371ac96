"""Where the shipped configs are: one resolver for every package, so a plain install works like a checkout.

Order: the ``QUAKELOOP_CONFIG_DIR`` environment variable (a lab's own configs folder), then the
``configs/`` folder of a checkout (an editable install or the source tree), then the copy a regular
install puts under ``<prefix>/share/quakeloop/configs`` (``[tool.setuptools.data-files]`` in
pyproject.toml). ``find_config`` resolves a path a user typed (``configs/rig.toml``) from any directory.
"""

from __future__ import annotations

import os
import site
import sys
from functools import lru_cache
from pathlib import Path

from core.errors import ConfigError

ENV_VAR = "QUAKELOOP_CONFIG_DIR"
#: the checkout's configs folder: next to the packages (core/ sits at the top of the source tree)
CHECKOUT_CONFIGS = Path(__file__).resolve().parent.parent / "configs"
#: where a regular (non-editable) install puts them, relative to an installation prefix
INSTALLED_SUBDIR = Path("share") / "quakeloop" / "configs"


def _installed_candidates() -> list[Path]:
    prefixes = [sys.prefix, sys.base_prefix, site.getuserbase()]
    return [Path(p) / INSTALLED_SUBDIR for p in dict.fromkeys(prefixes)]


@lru_cache(maxsize=4)
def _resolve(override: str | None) -> Path:
    if override:
        path = Path(override).expanduser()
        if not path.is_dir():
            raise ConfigError(f"{ENV_VAR}={override}: not a directory; point it at a folder laid out like "
                              "the shipped configs/ (rig.toml, quakeloop.dbc, systems/, dampers/, controllers/)")
        return path.resolve()
    for candidate in [CHECKOUT_CONFIGS, *_installed_candidates()]:
        if (candidate / "systems").is_dir():
            return candidate
    raise ConfigError(f"no configs folder found (looked in {CHECKOUT_CONFIGS} and "
                      f"{', '.join(str(p) for p in _installed_candidates())}); reinstall quakeloop or set {ENV_VAR}")


def config_dir() -> Path:
    """The configs folder in use (``QUAKELOOP_CONFIG_DIR``, else the checkout's, else the installed copy)."""
    return _resolve(os.environ.get(ENV_VAR) or None)


def config_path(*parts: str) -> Path:
    """A file or folder inside the configs folder, e.g. ``config_path("systems", "miso.toml")``."""
    return config_dir().joinpath(*parts)


def find_config(path: str | Path) -> Path:
    """A config path as typed: as given when it exists, else inside the configs folder.

    ``configs/rig.toml`` and ``rig.toml`` both find the shipped rig from any working directory; a path
    that exists nowhere is returned as given, so the caller's own "not found" error names it.
    """
    given = Path(path).expanduser()
    if given.exists() or given.is_absolute():
        return given
    parts = given.parts[1:] if given.parts and given.parts[0] == "configs" else given.parts
    inside = config_dir().joinpath(*parts) if parts else config_dir()
    return inside if inside.exists() else given
