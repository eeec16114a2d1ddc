"""Package discovery (the rest of the build is in pyproject.toml): every package under handdata/ is found, and the
two top-level folders the design keeps outside it are installed under it (handdata.converters, handdata.schemas)."""

from setuptools import find_packages, setup

setup(packages=find_packages(include=["handdata", "handdata.*"]) + ["handdata.converters", "handdata.schemas"])
