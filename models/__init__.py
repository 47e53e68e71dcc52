"""The shipped models as package data: installed as ``ttl_drake.models`` (pyproject.toml), found
with ``ttl_drake.resources.models_dir()``. Only data here; this file makes the folder a package."""
