"""Where the shipped data is: found through ``importlib.resources``, so it works installed.

The repository keeps the data at its top level (``models/``: weights, clips, bodies;
``diagrams/``: scenario files) and ``pyproject.toml`` installs those folders as the packages
``ttl_drake.models`` and ``ttl_drake.scenarios``: an editable install reads them in place, a wheel
or ``pip install .`` carries a copy. Nothing here looks at the source tree's layout.

Fetched data (motion-capture corpora, real footage) is never shipped: scripts take its location
as an argument, or read ``TTL_DRAKE_DATA`` (see ``data_dir``).
"""

from __future__ import annotations

import os
from importlib.resources import files
from pathlib import Path

# Where fetched data lives when a script is not told (README: "Data that is not shipped").
DATA_ENV = "TTL_DRAKE_DATA"


def _package_dir(package: str) -> Path:
    # Installed packages are folders on disk (no zip installs): a plain Path is what numpy,
    # torch and OpenCV need.
    return Path(str(files(package)))


def models_dir() -> Path:
    """The shipped ``models/`` folder (BlazePose, lifter, clips, bodies)."""
    return _package_dir("ttl_drake.models")


def scenarios_dir() -> Path:
    """The shipped ``diagrams/`` folder: one scenario YAML per runnable diagram."""
    return _package_dir("ttl_drake.scenarios")


def shipped_scenarios() -> list[str]:
    """Names of the shipped scenarios (``default``, ``sitl``, ...), sorted."""
    return sorted(p.stem for p in scenarios_dir().glob("*.yaml"))


def data_dir(name: str = "") -> Path:
    """``$TTL_DRAKE_DATA/name`` (default ``./data``): fetched corpora and footage, not shipped."""
    return Path(os.environ.get(DATA_ENV) or "data") / name
