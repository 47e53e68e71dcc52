"""The shipped scenarios as package data: installed as ``ttl_drake.scenarios`` (pyproject.toml),
found with ``ttl_drake.resources.scenarios_dir()``. Only data here; this file makes the folder a
package."""
