"""The package installs as a package: every subpackage and every shipped data file is in it.

pyproject.toml lists the packages by hand (the data folders are mapped into ``ttl_drake``) and the
data files by pattern; these tests check both lists against the source tree, and that the code
finds its data only through ``ttl_drake.resources``. CI also builds the wheel, installs it
non-editable into a fresh venv and runs ``ttl-drake simulate`` from another directory.
"""

from __future__ import annotations

import fnmatch
import re
import subprocess
import tomllib
from pathlib import Path

from ttl_drake.resources import models_dir, scenarios_dir, shipped_scenarios

REPO = Path(__file__).resolve().parents[1]
CONFIG = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]


def _tracked(folder: str) -> list[Path]:
    listed = subprocess.run(["git", "ls-files", folder], cwd=REPO, capture_output=True, text=True, check=True)
    return [Path(line) for line in listed.stdout.splitlines()]


def test_every_code_folder_is_a_listed_package():
    folders = {".".join(p.parent.relative_to(REPO).parts) for p in (REPO / "ttl_drake").rglob("__init__.py")}
    # The data folders: models/ and each folder in it, diagrams/.
    data = {"ttl_drake.scenarios"} | {
        ".".join(("ttl_drake", "models", *p.relative_to(REPO / "models").parts))
        for p in [REPO / "models", *(d for d in (REPO / "models").rglob("*") if d.is_dir())]
        if p.name != "__pycache__"
    }
    listed = set(CONFIG["packages"])
    assert folders | data == listed, (sorted(folders | data - listed), sorted(listed - folders - data))


def test_every_shipped_data_file_matches_a_package_data_pattern():
    for package, folder in (("ttl_drake.models", "models"), ("ttl_drake.scenarios", "diagrams")):
        assert CONFIG["package-dir"][package] == folder
        patterns = CONFIG["package-data"][package]
        for path in _tracked(folder):
            relative = path.relative_to(folder).as_posix()
            if relative == "__init__.py":
                continue
            # setuptools' "**/" also matches no folder at all.
            names = [relative] + ([relative] if "/" in relative else [])
            matched = any(
                fnmatch.fnmatch(n, pat) or fnmatch.fnmatch(n, pat.removeprefix("**/"))
                for n in names
                for pat in patterns
            )
            assert matched, f"{path} would be left out of the wheel (patterns {patterns})"


def test_the_data_is_found_through_the_package():
    assert (models_dir() / "lifter" / "lifter.pt").is_file()
    assert (models_dir() / "blazepose" / "pose_landmark_full.pt").is_file()
    assert (scenarios_dir() / "default.yaml").is_file()
    assert {"default", "sitl", "ui_demo", "orbit"} <= set(shipped_scenarios())


def test_no_code_finds_data_by_the_source_tree_layout():
    # `Path(__file__).parents[...] / "models"` breaks every non-editable install.
    for path in (REPO / "ttl_drake").rglob("*.py"):
        text = path.read_text()
        assert not re.search(r"__file__\)?\.(resolve\(\)\.)?parents?\b", text), path


def test_no_shipped_scenario_arms_the_vehicle():
    from ttl_drake.scenario import LoadScenario

    for name in shipped_scenarios():
        scenario = LoadScenario(scenarios_dir() / f"{name}.yaml")
        assert not getattr(scenario.vehicle, "allow_arming", False), name
