"""Packaging beyond what pyproject.toml can say: the data folders at the repository's top level
(``static/``, ``robot_description/``) are installed inside riskspace's own namespace as
``app.static`` and ``app.robot_description`` (see ``[tool.setuptools.package-dir]`` in
pyproject.toml and :mod:`app.data`); a ``find`` in pyproject.toml cannot list mapped packages."""

from setuptools import find_packages, setup

setup(packages=find_packages(include=["app", "app.*"]) + ["app.static", "app.robot_description"])
