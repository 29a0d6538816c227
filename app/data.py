"""Where riskspace's data folders are: ``static/`` (the UI's assets, sample skeleton motions) and
``robot_description/`` (the arm's DH table, URDF, SRDF, capsules, meshes).

Both live at the repository's top level and are installed inside this distribution's own
namespace, as ``app/static`` and ``app/robot_description`` (``setup.py`` maps them), so nothing
generic like a top-level ``robot_description`` package is installed beside other software's.
A checkout (``PYTHONPATH=.`` or ``pip install -e .``) reads the top-level folders directly.
"""

from __future__ import annotations

from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parent


def data_dir(name: str) -> Path:
    """``app/<name>`` of an installed distribution, else ``<repository>/<name>`` of a checkout."""
    for cand in (PACKAGE_DIR / name, PACKAGE_DIR.parent / name):
        if cand.is_dir():
            return cand
    raise FileNotFoundError(f"riskspace's data folder {name!r} is missing (looked in {PACKAGE_DIR} and {PACKAGE_DIR.parent})")


STATIC_DIR = data_dir("static")
DESCRIPTION_DIR = data_dir("robot_description")
