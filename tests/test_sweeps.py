"""The sweep runner on local Ray (ttl_drake/sweeps.py): the table, the resume, the determinism.

Each sweep runs in a subprocess (one Ray session each, so the worker count really differs), in a
network namespace of its own when the test can make one (root, util-linux): Ray's processes then
cannot reach any other address. The trials are the Monte Carlo safety trials (ms each); what the
runner returns is compared with the trial function called directly, here.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from ttl_drake.planning.monte_carlo import safety_trial
from ttl_drake.sweeps import TRIAL_ID, read_table, trial_id

pytest.importorskip("ray")

SCRIPT = """
import json, sys
from ttl_drake.sweeps import run_sweep
seeds, table, workers, trial = json.loads(sys.argv[1]), sys.argv[2], int(sys.argv[3]), sys.argv[4]
rows = run_sweep(trial, [{"seed": s} for s in seeds], table, workers=workers, progress=False,
                 paths=[sys.argv[5]])
print(json.dumps({"stats": run_sweep.last_stats, "ids": [r["trial_id"] for r in rows]}))
"""
SAFETY = "ttl_drake.planning.monte_carlo:safety_trial"


def flaky_trial(config: dict, context=None) -> dict:
    """Fails for every fifth seed unless TTL_SWEEP_FIXED is set; else the seed's square."""
    if config["seed"] % 5 == 0 and not os.environ.get("TTL_SWEEP_FIXED"):
        raise ValueError(f"seed {config['seed']} fails")
    return {"square": config["seed"] ** 2}


def _sweep(seeds, table: Path, workers: int, trial: str = SAFETY, env: dict | None = None) -> dict:
    folder = str(Path(__file__).parent)
    command = [sys.executable, "-c", SCRIPT, json.dumps(seeds), str(table), str(workers), trial, folder]
    if shutil.which("unshare") and shutil.which("ip") and os.geteuid() == 0:
        command = ["unshare", "-n", "sh", "-c", 'ip link set lo up && exec "$@"', "sh", *command]
    result = subprocess.run(
        command, capture_output=True, text=True, timeout=300, env={**os.environ, **(env or {})}
    )
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-4000:]
    return json.loads(result.stdout.strip().splitlines()[-1])


def test_a_sweep_resumes_and_is_the_same_whatever_the_workers(tmp_path):
    table = tmp_path / "trials.csv"
    # An "interrupted" sweep: the first 8 requests only; then all 20 resume from the table.
    first = _sweep(list(range(8)), table, workers=2)
    assert first["stats"]["ran"] == 8 and first["stats"]["already_done"] == 0
    full = _sweep(list(range(20)), table, workers=2)
    assert full["stats"] == {**full["stats"], "trials": 20, "already_done": 8, "ran": 12}
    again = _sweep(list(range(20)), table, workers=2)
    assert again["stats"]["ran"] == 0  # finished: nothing runs again

    # The tidy table: config columns, the trial id, the metrics; one row per trial.
    rows = read_table(table)
    assert len(rows) == 20 and len({r[TRIAL_ID] for r in rows}) == 20
    assert list(rows[0])[:3] == ["seed", TRIAL_ID, "error"] and not any(r["error"] for r in rows)
    # Every row is the trial function's own answer for its config (called here, directly).
    for row in rows:
        assert row[TRIAL_ID] == trial_id({"seed": row["seed"]})
        direct = safety_trial({"seed": row["seed"]})
        for key, value in direct.items():
            if isinstance(value, float) and value != value:  # NaN (an infeasible plan's extremes)
                assert row[key] == "" or row[key] != row[key]
            else:
                assert row[key] == value, (row["seed"], key)

    # One worker, the trials in another order, another table: the same rows.
    single = tmp_path / "single.csv"
    _sweep(list(reversed(range(20))), single, workers=1)
    assert json.dumps(read_table(single)) == json.dumps(rows)  # (NaN == NaN as text)


def test_the_table_keeps_trial_ids_as_text_and_values_as_numbers(tmp_path):
    # An id of digits only, and one that reads like a float: both stay the text they are.
    table = tmp_path / "t.csv"
    table.write_text(
        "seed,trial_id,x,ok,note\n1,0123456789012345,0.1,True,\n2,12e4567890abcdef,nan,False,a b\n"
    )
    rows = read_table(table)
    assert [r[TRIAL_ID] for r in rows] == ["0123456789012345", "12e4567890abcdef"]
    assert rows[0]["seed"] == 1 and rows[0]["x"] == 0.1 and rows[0]["ok"] is True and rows[0]["note"] == ""
    assert rows[1]["x"] != rows[1]["x"] and rows[1]["ok"] is False and rows[1]["note"] == "a b"


def test_a_failing_trial_is_a_row_with_its_error_and_runs_again_on_resume(tmp_path):
    table = tmp_path / "flaky.csv"
    first = _sweep(list(range(20)), table, workers=2, trial="test_sweeps:flaky_trial")
    assert first["stats"]["ran"] == 20 and first["stats"]["errors"] == 4
    rows = {r["seed"]: r for r in read_table(table)}
    assert rows[5]["error"] == "ValueError: seed 5 fails" and rows[5]["square"] == ""
    assert rows[6]["error"] == "" and rows[6]["square"] == 36
    # Fixed: the resume runs only the four that failed; every row is now a result.
    second = _sweep(list(range(20)), table, 2, "test_sweeps:flaky_trial", {"TTL_SWEEP_FIXED": "1"})
    assert second["stats"]["ran"] == 4 and second["stats"]["errors"] == 0
    rows = read_table(table)
    assert len(rows) == 20 and all(r["error"] == "" and r["square"] == r["seed"] ** 2 for r in rows)


def test_a_line_cut_short_by_a_killed_sweep_is_dropped(tmp_path):
    from ttl_drake.sweeps import _Appender

    table = tmp_path / "t.csv"
    table.write_text("seed,trial_id,error,square\n1,aaaa,,1\n2,bbbb,,4\n3,cc")  # killed mid-line
    assert [r["seed"] for r in read_table(table)] == [1, 2]
    with _Appender(table) as out:
        out.write({"seed": 3, "trial_id": "cccc", "error": "", "square": 9})
    assert [(r["seed"], r["square"]) for r in read_table(table)] == [(1, 1), (2, 4), (3, 9)]
