"""The bundled scenarios (``scenarioN.toml``) and their planned missions (``.plan``/``.waypoints``).

This folder ships as the package ``mission_planner.missions`` (see ``setup.py``) so an installed
copy finds them with ``importlib.resources``; ``mission_planner.scenario.resolve_scenario``
looks them up by name.
"""
