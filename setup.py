"""The package list, which pyproject.toml cannot state: every package under pcnormal/ (found, so
that a new subpackage ships without an edit here) plus ``pcnormal.weights``, the repository's
top-level ``weights/`` folder (``[tool.setuptools.package-dir]`` in pyproject.toml maps it). All
other settings are in pyproject.toml."""
from setuptools import find_namespace_packages, setup

setup(packages=find_namespace_packages(include=["pcnormal", "pcnormal.*"]) + ["pcnormal.weights"])
