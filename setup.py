"""Package layout only; the metadata is in pyproject.toml.

The bundled scenarios stay in ``missions/`` at the repository root and ship as the subpackage
``mission_planner.missions`` (with their ``.toml``, ``.plan`` and ``.waypoints`` files as package
data), so a non-editable install finds them too. ``find_packages`` keeps new subpackages in.
"""
from setuptools import find_packages, setup

setup(
    packages=find_packages(include=["mission_planner", "mission_planner.*", "sitl_sim", "sitl_sim.*"])
    + ["mission_planner.missions"],
    package_dir={"mission_planner.missions": "missions"},
    package_data={"mission_planner.missions": ["*.toml", "*.plan", "*.waypoints"]},
)
