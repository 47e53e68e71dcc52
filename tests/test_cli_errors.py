"""Every user mistake gets one line that names it and a documented exit code, never a traceback.

The table drives each command with a bad input; each row says the exit code and words the line
must contain. The closed pipe and Ctrl-C run the real console script in a subprocess.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ttl_drake import cli
from ttl_drake.errors import EXIT_CODES, exit_code_table

REPO = Path(__file__).resolve().parents[1]
NO_AUTOPILOT = "udpin:127.0.0.1:9"  # the discard port on loopback: nothing answers there


def _files(tmp: Path) -> dict[str, str]:
    """The bad inputs on disk; ``{name}`` in a row's arguments is replaced by its path."""
    (tmp / "empty.yaml").write_text("")
    (tmp / "comments.yaml").write_text("# only a comment\n\n")
    (tmp / "binary.yaml").write_bytes(b"\x89PNG\r\n\x1a\n\x00\xff\xfe")
    (tmp / "list.yaml").write_text("- duration: 5\n")
    (tmp / "syntax.yaml").write_text("duration: [1, 2\n")
    (tmp / "unknown_field.yaml").write_text("durations: 5\n")
    (tmp / "not_a_number.yaml").write_text("duration: soon\n")
    (tmp / "out_of_range.yaml").write_text("subject: {height: 2.5}\n")
    (tmp / "unknown_tag.yaml").write_text("flight: !Orbit {}\n")
    (tmp / "unknown_clip.yaml").write_text("subject: {clip: moonwalk}\n")
    (tmp / "missing_clip_file.yaml").write_text(f"subject: {{clip: {tmp / 'nowhere.npz'}}}\n")
    (tmp / "unknown_body.yaml").write_text("subject: {body: cmu999}\n")
    (tmp / "arming.yaml").write_text(
        "vehicle: !MavlinkVehicle {allow_arming: true}\nflight: !ThroughTheLens {}\n"
    )
    (tmp / "a_file").write_text("not a folder\n")
    (tmp / "no_camera").mkdir()
    (tmp / "empty_corpus").mkdir()
    return {p.name.replace(".yaml", ""): str(p) for p in tmp.iterdir()}


# (arguments, exit code, words the one line must contain)
CASES = [
    # simulate: the scenario file
    (["simulate", "{tmp}/missing.yaml"], 2, "scenario file not found"),
    (["simulate", "nosuch"], 2, "shipped scenario: default"),
    (["simulate", "{no_camera}"], 2, "is not a file"),
    (["simulate", "{empty}"], 2, "the file is empty"),
    (["simulate", "{comments}"], 2, "the file is empty"),
    (["simulate", "{binary}"], 2, "not a text file"),
    (["simulate", "{list}"], 2, "must be a mapping of fields"),
    (["simulate", "{syntax}"], 2, "not valid YAML at line 2"),
    (["simulate", "{unknown_field}"], 2, "unknown field durations"),
    (["simulate", "{not_a_number}"], 2, "duration = 'soon' is not a number"),
    (["simulate", "{out_of_range}"], 2, "subject.height = 2.5 is outside [1.4, 2.2]"),
    (["simulate", "{unknown_tag}"], 2, "unknown tag !Orbit (one of !ScriptedOrbit, !ThroughTheLens)"),
    (["simulate", "{unknown_clip}"], 2, "subject.clip = 'moonwalk' is not a shipped clip"),
    (["simulate", "{missing_clip_file}"], 2, "no such file"),
    (["simulate", "{unknown_body}"], 2, "subject.body = 'cmu999'"),
    (["simulate", "{arming}"], 2, "allow_arming cannot be set in a file"),
    # simulate: the arguments (argparse's own one line)
    (["simulate", "--duration", "-1"], 2, "must be a finite number > 0, got -1"),
    (["simulate", "--duration", "soon"], 2, "'soon' is not a number"),
    (["simulate", "--duration", "nan"], 2, "must be a finite number > 0"),
    (["simulate", "--port", "70000", "--ui"], 2, "must be in [0, 65535]"),
    (["simulate", "--out", "{a_file}", "--duration", "1"], 2, "File exists"),
    (["simulate", "orbit", "--ui"], 2, "flies a !ScriptedOrbit, which takes no commands"),
    (["teleport"], 2, "invalid choice: 'teleport'"),
    ([], 2, "the following arguments are required: command"),
    # localize
    (["localize"], 2, "give a RECORDING folder"),
    (["localize", "{a_file}"], 2, "is a file; a recording is a folder"),
    (["localize", "{tmp}/nowhere"], 2, "recording folder not found"),
    (["localize", "{no_camera}"], 2, "camera.json is missing"),
    (
        ["localize", "--log", "{tmp}/flight.tlog"],
        2,
        "localize --log also needs --video, --camera, --time-offset",
    ),
    (
        [
            "localize",
            "--log",
            "{tmp}/flight.tlog",
            "--video",
            "v.mp4",
            "--camera",
            "c.json",
            "--time-offset",
            "0",
        ],
        2,
        "c.json is missing",
    ),  # fmt: skip
    (["localize", "{no_camera}", "--mode", "zoom"], 2, "invalid choice: 'zoom'"),
    # fly: refused before anything is sent
    (["fly", "--video", "{tmp}/nope.mp4", "--mavlink", NO_AUTOPILOT], 2, "video = '"),
    (["fly", "--signing-key", "{tmp}/key", "--mavlink", NO_AUTOPILOT], 2, "signing_key_file"),
    (
        ["fly", "--takeoff-altitude", "30", "--max-altitude", "10", "--mavlink", NO_AUTOPILOT],
        2,
        "takeoff_altitude",
    ),
    (["fly", "--wait", "0", "--mavlink", NO_AUTOPILOT], 2, "must be a finite number > 0"),
    (["fly", "{arming}", "--mavlink", NO_AUTOPILOT], 2, "allow_arming cannot be set in a file"),
    (["fly", "--mavlink", "", "--dry-run"], 2, "url must not be empty"),
    (
        ["fly", "--dry-run", "--mavlink", NO_AUTOPILOT, "--wait", "0.3"],
        4,
        "no autopilot heard on " + NO_AUTOPILOT,
    ),
    (["fly", "orbit", "--mavlink", NO_AUTOPILOT], 2, "!ScriptedOrbit needs ground truth"),
    # clips
    (["clips", "--corpus", "{tmp}/nowhere"], 2, "not a folder"),
    (["clips", "--corpus", "{empty_corpus}"], 2, "no clips (*.npz)"),
]


@pytest.mark.parametrize("argv,code,words", CASES, ids=[" ".join(c[0]) or "(nothing)" for c in CASES])
def test_a_bad_input_gets_one_line_and_its_exit_code(argv, code, words, tmp_path, capsys):
    names = _files(tmp_path) | {"tmp": str(tmp_path)}
    argv = [a.format(**names) for a in argv]
    try:
        got = cli.main(argv)
    except SystemExit as e:  # argparse: usage line + one error line
        got = e.code
    out = capsys.readouterr()
    lines = [ln for ln in out.err.splitlines() if ln.strip()]
    assert got == code, out.err
    assert "Traceback" not in out.err + out.out
    # argparse prints its usage before the line; everything else prints the line alone.
    message = lines[-1] if lines else ""
    assert lines and (len(lines) == 1 or lines[0].startswith("usage:")), out.err
    assert words in message, message
    assert message.startswith("ttl-drake"), message


def test_shipped_scenarios_are_found_by_name():
    assert cli.scenario_file("sitl").name == "sitl.yaml"
    assert cli.scenario_file("ui_demo.yaml").name == "ui_demo.yaml"
    assert cli.scenario_file(None).name == "default.yaml"


def _console(*args: str, **kwargs) -> subprocess.Popen:
    return subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys; from ttl_drake.cli import console_main; sys.exit(console_main())",
            *args,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kwargs,
    )


def test_a_closed_pipe_ends_quietly_with_141():
    # `ttl-drake clips | head -1`: the reader goes away after its first line.
    proc = _console("clips")
    first = proc.stdout.readline()
    proc.stdout.close()
    err = proc.stderr.read()
    assert proc.wait(timeout=60) == 141 and first.strip() and err == ""


def test_ctrl_c_writes_the_run_so_far_and_exits_130(tmp_path):
    out = tmp_path / "run"
    proc = _console("simulate", "--duration", "60", "--out", str(out), "--quiet")
    deadline = time.monotonic() + 120
    while not (out / "diagram.dot").exists() and time.monotonic() < deadline:  # built and running
        time.sleep(0.2)
    time.sleep(5.0)
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr
    assert re.search(r"interrupted at [\d.]+ s; the run so far is in", stderr), stderr
    summary = json.loads((out / "summary.json").read_text())
    assert 0 <= summary["interrupted_at_s"] < 60
    assert (out / "signals.npz").is_file() and (out / "camera.mp4").is_file()


def test_a_defect_still_shows_its_traceback_and_exits_1(tmp_path):
    # Not a user mistake: an exception of ours must not be hidden behind a tidy line.
    env = dict(os.environ, PYTHONPATH=str(tmp_path))
    (tmp_path / "sitecustomize.py").write_text(
        "import ttl_drake.cli as c\n"
        "def boom(args):\n    raise RuntimeError('a planted defect')\n"
        "c._clips = boom\n"
    )
    proc = _console("clips", env=env)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 1
    assert "Traceback" in err and "a planted defect" in err and "please report it" in err


@pytest.mark.parametrize("command", ["simulate", "localize", "fly", "clips"])
def test_help_gives_units_defaults_and_exit_codes(command, capsys):
    with pytest.raises(SystemExit) as done:
        cli.main([command, "--help"])
    assert done.value.code == 0
    text = capsys.readouterr().out
    assert "exit codes:" in text and exit_code_table() in text
    text = " ".join(text.split())  # argparse wraps the help lines
    if command == "fly":
        for words in (
            "[m] (default: 2.5)",
            "(default: 30)",
            "[s] (default: 10.0)",
            "default: udpin:127.0.0.1:14550",
        ):
            assert words in text, words


def test_the_readme_tables_match_the_code():
    readme = (REPO / "README.md").read_text()
    # The exit-code table, row by row.
    for code, meaning in EXIT_CODES:
        cell = meaning.replace("|", "\\|")  # a table cell escapes its pipes
        assert re.search(rf"^\| {code} \| {re.escape(cell)} \|$", readme, re.M), (code, meaning)
    # The MAVLink default the README states is the code's.
    from ttl_drake.hardware.config import MavlinkVehicle

    stated = re.search(r"`--mavlink` defaults to `([^`]+)`", readme)
    assert stated and stated.group(1) == MavlinkVehicle().url
    for field in ("takeoff_altitude", "geofence_radius", "max_altitude"):
        stated = re.search(rf"`--{field.replace('_', '-')}` defaults to ([\d.]+) m", readme)
        assert stated and float(stated.group(1)) == getattr(MavlinkVehicle(), field), field
