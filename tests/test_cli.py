"""The ``riskspace`` command line as a user meets it: real subprocesses, real files, real ports.

Every user mistake on every command is ONE line on stderr, ``riskspace CMD: ...``, exit code 2,
and no traceback: a missing file, a file of the wrong type, a busy port (servers), a bad value.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _env(**extra) -> dict:
    env = dict(os.environ, PYTHONPATH=str(ROOT), **extra)
    env.pop("RISKSPACE_DEBUG", None)
    return env


def cli(*args, cwd, timeout=240, env=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "app", *map(str, args)], cwd=cwd, env=env or _env(),
                          capture_output=True, text=True, timeout=timeout)


def assert_one_line_error(res: subprocess.CompletedProcess, cmd: str, *needles: str):
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2, (res.returncode, res.stderr[-2000:])
    assert "Traceback" not in res.stderr, res.stderr[-3000:]
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith(f"riskspace {cmd}: "), lines[0]
    for n in needles:
        assert n in lines[0], (n, lines[0])


@pytest.fixture()
def busy_port():
    """A port something else is listening on."""
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    yield s.getsockname()[1]
    s.close()


@pytest.fixture()
def files(tmp_path):
    """The wrong files a newcomer feeds: JSON where NDJSON/MCAP/TOML is expected, a text file."""
    (tmp_path / "walkby.json").write_text('{"scenario": "walkby", "k_r": 400}\n')
    (tmp_path / "notes.txt").write_text("hello\nthis is not a skeleton\n")
    (tmp_path / "motions").mkdir()
    (tmp_path / "motions" / "bad.ndjson").write_text("not json\n")
    return tmp_path


# (command args, what the line must name); {busy} is a port in use
CASES = {
    "serve": [
        (["serve", "--no-ui", "--api-port", "0", "--source", "file:missing.ndjson"], ["missing.ndjson"]),
        (["serve", "--no-ui", "--api-port", "0", "--source", "file:walkby.json"], ["walkby.json", "skel/1"]),
        (["serve", "--no-ui", "--api-port", "0", "--camera", "missing.toml"], ["missing.toml"]),
        (["serve", "--no-ui", "--api-port", "0", "--drives", "walkby.json"], ["walkby.json", "TOML"]),
        (["serve", "--no-ui", "--api-port", "{busy}"], ["API port {busy}", "in use", "--api-port"]),
        (["serve", "--api-port", "0", "--ui-port", "{busy}"], ["UI port {busy}", "in use", "--ui-port"]),
        (["serve", "--no-ui", "--api-port", "0", "--allow-host", "a b"], ["--allow-host"]),
    ],
    "record": [
        (["record", "--duration", "0.1", "--out", "r.mcap", "--source", "file:missing.ndjson"], ["missing.ndjson"]),
        (["record", "--duration", "0.1", "--out", "r.mcap", "--source", "file:notes.txt"], ["notes.txt", "skel/1"]),
        (["record", "--duration", "0.1", "--out", "nodir/r.mcap"], ["nodir"]),
        (["record", "--duration", "0.1", "--out", "r.mcap", "--camera", "walkby.json"], ["walkby.json"]),
        (["record", "--duration", "-1", "--out", "r.mcap"], ["--duration"]),
    ],
    "replay": [
        (["replay", "missing.mcap"], ["missing.mcap"]),
        (["replay", "walkby.json"], ["walkby.json", "recording"]),
        (["replay", "walkby.json", "--ui", "--ui-port", "0"], ["walkby.json", "recording"]),
        (["replay", "{run}", "--ui", "--ui-port", "{busy}"], ["UI port {busy}", "in use"]),
        (["replay", "{run}", "--report", "nodir/r.json"], ["nodir"]),
    ],
    "calibrate": [
        (["calibrate", "--points", "missing.csv", "--out", "c.toml"], ["missing.csv"]),
        (["calibrate", "--points", "walkby.json", "--out", "c.toml"], ["walkby.json"]),
        (["calibrate", "--points", "walkby.json"], ["--out"]),
    ],
    "reproduce": [
        (["reproduce", "sim1", "--out", "notes.txt"], ["notes.txt", "folder"]),
        (["reproduce", "sim9", "--out", "o"], ["sim9"]),
    ],
    "bench": [
        (["bench", "--ticks", "-5"], ["--ticks"]),
        (["bench", "--loop", "--seconds", "0"], ["--seconds"]),
    ],
    "drives-emulator": [
        (["drives-emulator", "--out", "nodir/drives.toml"], ["nodir"]),
        (["drives-emulator", "--out", "motions"], ["motions"]),
        (["drives-emulator", "--q0", "1", "2"], ["--q0"]),
    ],
    "evaluate": [
        (["evaluate", "--motions", "missing", "--out", "o"], ["missing"]),
        (["evaluate", "--motions", "motions", "--out", "o"], ["bad.ndjson"]),
        (["evaluate", "--out", "notes.txt"], ["notes.txt", "folder"]),
        (["evaluate", "--only", "walkby.json", "--out", "o"], ["walkby.json"]),
    ],
}


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> Path:
    from app.cli import main

    run = tmp_path_factory.mktemp("run") / "exp2.mcap"
    assert main(["record", "--duration", "2.0", "--out", str(run), "--quiet", "--rate", "500"]) == 0
    return run


@pytest.mark.parametrize("cmd", list(CASES))
def test_every_user_mistake_is_one_line_and_exit_2(cmd, files, busy_port, recorded):
    for args, needles in CASES[cmd]:
        fill = {"busy": busy_port, "run": recorded}
        res = cli(*[a.format(**fill) for a in args], cwd=files)
        assert_one_line_error(res, cmd, *[n.format(**fill) for n in needles])
        assert not (files / "r.mcap").exists() and not (files / "o").exists()  # refused before anything ran


def test_usage_errors_are_one_line(tmp_path):
    res = cli("serve", "--ui-port", "eighty", cwd=tmp_path)
    assert_one_line_error(res, "serve", "--ui-port", "eighty", "riskspace serve --help")
    res = cli("frobnicate", cwd=tmp_path)
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1 and "frobnicate" in res.stderr


@pytest.mark.realtime
def test_port_0_picks_free_ports_and_prints_the_urls_used(tmp_path):
    """``--ui-port 0 --api-port 0``: the printed URLs are the bound ports, and they answer."""
    proc = subprocess.Popen([sys.executable, "-m", "app", "serve", "--ui-port", "0", "--api-port", "0",
                             "--source", "file:" + str(ROOT / "static" / "motions" / "walk_in_stop.ndjson"),
                             "--recordings", str(tmp_path)], cwd=tmp_path, env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        api = ui = None
        deadline = time.monotonic() + 180
        seen = []
        while (api is None or ui is None) and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            seen.append(line)
            if m := re.search(r"API (http://127\.0\.0\.1:(\d+))/api/state", line):
                api = m.group(1)
            if m := re.match(r"UI (http://127\.0\.0\.1:(\d+))\s*$", line):
                ui = m.group(1)
        assert api and ui, "".join(seen) + proc.stderr.read() if proc.poll() is not None else "".join(seen)
        assert not api.endswith(":0") and not ui.endswith(":0") and api != ui
        assert httpx.get(api + "/api/health", timeout=5).json()["status"] == "ok"
        page = httpx.get(ui + "/", timeout=5)
        assert page.status_code == 200 and "<html" in page.text.lower()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0
        assert "Traceback" not in proc.stderr.read()
    finally:
        proc.kill()


def test_a_busy_ui_port_is_never_moved_to_the_next(busy_port):
    """In process: the UI server refuses a taken port (viser alone would bind the next one)."""
    from app.ports import PortInUse
    from app.ui.app import open_viser

    with pytest.raises(PortInUse, match=f"UI port {busy_port} .*in use"):
        open_viser("127.0.0.1", busy_port, "riskspace")
