"""Experiment sweeps on Ray: the same script on a laptop and on a cluster.

A sweep is a list of trial configs (flat dicts of JSON scalars, the seed among them) and a trial
function ``"module:function"`` that maps one config to a flat dict of metrics, a pure function of
the config. ``run_sweep`` runs the trials not yet in the table on Ray workers and appends each
result as it arrives to one tidy CSV table (the config's columns, then ``trial_id``, then the
metrics), so an interrupted sweep resumes where it stopped and a finished one reruns in seconds.

* Local by default: ``ray.init`` on this machine's cores (``workers``), its processes on 127.0.0.1,
  no dashboard. ``address="auto"`` or ``"ray://head:10001"`` runs the same sweep on a cluster (the
  nodes need this package installed: ``pip install -e .[sweeps]``).
* Deterministic per seed whatever the number of workers: a trial sees only its config (each worker
  runs with one torch thread), and the table is sorted by ``trial_id`` when read.
* A trial that raises (or whose worker dies) is a row with its ``error``; the sweep goes on, and
  the next resume runs it again. ``None`` is stored as an empty cell and read back as "".
* A worker runs ``setup(*setup_args)`` once (loading a network, say) and passes what it returns to
  every trial as ``context``. ``paths`` go first on the workers' ``sys.path`` (a script's folder,
  for a trial function defined in a script; on a cluster, the same checkout on every node).
"""

from __future__ import annotations

import csv
import hashlib
import importlib
import json
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

TRIAL_ID = "trial_id"
ERROR = "error"  # the column of a trial that raised (run again on the next resume)


def trial_id(config: dict) -> str:
    """A stable name for a config: the same config is the same trial on every machine and rerun."""
    return hashlib.sha1(json.dumps(config, sort_keys=True).encode()).hexdigest()[:16]


def resolve(path: str) -> Callable:
    """The function named ``"package.module:function"``."""
    module, _, name = path.partition(":")
    if not name:
        raise ValueError(f"a trial function is 'module:function', got {path!r}")
    return getattr(importlib.import_module(module), name)


def read_table(table: str | Path) -> list[dict]:
    """The table's rows (values parsed back to numbers where they are numbers), one per trial id
    (the last written: a trial that failed and ran again), sorted by trial id. A line cut short
    by a killed sweep is left out."""
    table = Path(table)
    if not table.exists():
        return []
    rows = {}
    with table.open(newline="") as f:
        for row in csv.DictReader(f):
            if None in row.values() or None in row:
                continue  # incomplete (or overlong) line
            # (The trial id stays text: a hex id of digits only, or like "12e4...", is not a number.)
            rows[row[TRIAL_ID]] = {k: v if k == TRIAL_ID else _parse(v) for k, v in row.items()}
    return [rows[k] for k in sorted(rows)]


def _parse(value: str):
    if value in ("True", "False"):
        return value == "True"
    try:
        number = float(value)
    except ValueError:
        return value
    return int(number) if number.is_integer() and "." not in value and "e" not in value.lower() else number


class _Worker:
    """One Ray actor: imports the trial function (and runs the setup) once."""

    def __init__(self, trial: str, setup: str | None, setup_args: tuple, paths: tuple):
        import torch

        torch.set_num_threads(1)  # a trial must not depend on the worker count, nor fight for cores
        sys.path[:0] = [p for p in paths if p not in sys.path]
        self.trial = resolve(trial)
        self.context = resolve(setup)(*setup_args) if setup else None

    def run(self, config: dict) -> dict:
        """The trial's metrics, or ``{"error": ...}`` if it raised (the sweep goes on)."""
        try:
            return self.trial(dict(config), self.context)
        except Exception as e:  # one trial's failure is a row of the table, not the end of the sweep
            return {ERROR: f"{type(e).__name__}: {e}"}


def run_sweep(
    trial: str,
    configs: Sequence[dict],
    table: str | Path,
    *,
    setup: str | None = None,
    setup_args: tuple = (),
    paths: Sequence[str | Path] = (),
    address: str | None = None,
    workers: int | None = None,
    progress: bool = True,
    desc: str = "trials",
) -> list[dict]:
    """Runs the configs' trials that ``table`` does not hold yet; returns all rows of the table
    (the config, ``trial_id``, the metrics) sorted by trial id. See the module docstring."""
    import ray
    from tqdm import tqdm

    table = Path(table)
    table.parent.mkdir(parents=True, exist_ok=True)
    by_id = {}
    for config in configs:
        _check_config(config)
        by_id[trial_id(config)] = dict(config)
    done = {r[TRIAL_ID] for r in read_table(table) if not r.get(ERROR)}
    todo = [i for i in by_id if i not in done]
    stats = {
        "trials": len(by_id),
        "already_done": len(by_id) - len(todo),
        "ran": 0,
        "errors": 0,
        "wall_s": 0.0,
    }
    start = time.perf_counter()
    if todo:
        _init_ray(address, workers)
        n = max(1, min(len(todo), int(ray.cluster_resources().get("CPU", 1))))
        actor = ray.remote(num_cpus=1)(_Worker)
        paths = tuple(str(Path(p).resolve()) for p in paths)

        def new_worker():
            return actor.remote(trial, setup, tuple(setup_args), paths)

        pool = [new_worker() for _ in range(n)]
        pending, queue = {}, list(todo)
        for a in pool:
            if queue:
                tid = queue.pop()
                pending[a.run.remote(by_id[tid])] = (a, tid)
        bar = tqdm(total=len(todo), unit="trial", desc=desc, disable=not progress, file=sys.stderr)
        try:
            with _Appender(table) as out:
                while pending:
                    ready, _ = ray.wait(list(pending), num_returns=1)
                    a, tid = pending.pop(ready[0])
                    try:
                        metrics = ray.get(ready[0])
                    except ray.exceptions.RayError as e:  # the worker died (or its setup failed)
                        metrics = {ERROR: f"{type(e).__name__}: {str(e).splitlines()[0]}"}
                        ray.kill(a)
                        pool.remove(a)
                        a = new_worker()
                        pool.append(a)
                    stats["errors"] += bool(metrics.get(ERROR))
                    out.write({**by_id[tid], TRIAL_ID: tid, ERROR: "", **metrics})
                    stats["ran"] += 1
                    bar.update()
                    if queue:
                        tid = queue.pop()
                        pending[a.run.remote(by_id[tid])] = (a, tid)
        finally:
            bar.close()
            for a in pool:
                ray.kill(a)
    stats["wall_s"] = time.perf_counter() - start
    run_sweep.last_stats = stats
    wanted = set(by_id)
    return [r for r in read_table(table) if r[TRIAL_ID] in wanted]


run_sweep.last_stats = {}


def _check_config(config: dict) -> None:
    for k, v in config.items():
        if not isinstance(k, str) or k == TRIAL_ID:
            raise ValueError(f"config key {k!r}: keys are strings other than {TRIAL_ID!r}")
        if not (v is None or isinstance(v, (str, bool, int, float))):
            raise ValueError(f"config {k}={v!r}: values are JSON scalars (a flat, tidy table)")
        if isinstance(v, float) and not math.isfinite(v):
            raise ValueError(f"config {k}={v!r}: not finite")


def _init_ray(address: str | None, workers: int | None) -> None:
    import ray

    if ray.is_initialized():
        return
    quiet = dict(include_dashboard=False, log_to_driver=False, logging_level="ERROR")
    if address:
        ray.init(address=address, **quiet)
    else:
        # This machine only: every Ray process on loopback.
        ray.init(num_cpus=workers or os.cpu_count(), _node_ip_address="127.0.0.1", **quiet)


class _Appender:
    """Appends result rows to the CSV table, one flushed line each (a killed sweep keeps them); a
    row with columns the table lacks rewrites it with them (an error row first, metrics later)."""

    def __init__(self, table: Path):
        self.table = table
        self.columns: list[str] | None = None
        if table.exists() and table.stat().st_size:
            text = table.read_text()
            if not text.endswith("\n"):  # a line cut short by a killed sweep: dropped
                table.write_text(text[: text.rfind("\n") + 1])
            with table.open(newline="") as f:
                self.columns = next(csv.reader(f), None)

    def __enter__(self):
        self.file = self.table.open("a", newline="")
        return self

    def write(self, row: dict) -> None:
        if self.columns is None:
            self.columns = list(row)
            csv.writer(self.file).writerow(self.columns)
        new = [c for c in row if c not in self.columns]
        if new:
            self.file.close()
            old = read_table(self.table)
            self.columns += new
            with self.table.open("w", newline="") as f:
                writer = csv.writer(f)
                writer.writerow(self.columns)
                for r in old:
                    writer.writerow([_cell(r.get(c)) for c in self.columns])
            self.file = self.table.open("a", newline="")
        csv.writer(self.file).writerow([_cell(row.get(c)) for c in self.columns])
        self.file.flush()

    def __exit__(self, *exc):
        self.file.close()


def _cell(value):
    if hasattr(value, "item"):  # a numpy scalar
        value = value.item()
    if isinstance(value, float):
        return repr(value)  # round-trips exactly
    return "" if value is None else value
