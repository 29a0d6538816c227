"""The repository's layout as a newcomer and an installer meet it.

* the README's ``--source file:static/...`` examples parse and drive the engine headless;
* ``static/motions/`` are the exporter's own output (regenerable) and small;
* a NON-editable install carries ``static/`` and ``robot_description/`` inside the ``app``
  namespace (no generic top-level ``robot_description``) and finds them from outside the repo;
* UI recordings (``recordings/``) are ignored by git.
"""

from __future__ import annotations

import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MOTIONS = ROOT / "static" / "motions"


def _readme_static_commands() -> list[list[str]]:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    return [shlex.split(m.group(1)) for m in re.finditer(r"^riskspace (.*--source file:static/\S+.*)$", text, re.M)]


def test_the_readme_static_examples_parse_and_run_headless(monkeypatch):
    from app.cli import _engine_from_args, build_parser
    from app.runtime.schedule import FrameSchedule

    commands = _readme_static_commands()
    assert commands, "the README shows no `riskspace ... --source file:static/...` example"
    monkeypatch.chdir(ROOT)  # the README's paths are relative to the repository
    for argv in commands:
        args = build_parser().parse_args(argv)
        path = Path(args.source[len("file:"):])
        assert path.is_file(), f"README example names {path}, which is not in the repository"
        eng = _engine_from_args(args, realtime=False)
        eng.set_schedule(FrameSchedule.from_ndjson(path, eng.dt_s, eng.k, eng.rejects))
        eng.run_ticks(200)  # 0.2 s of robot time: the file's first frames reach the loop
        snap = eng.snapshot()
        assert snap["tick"] >= 200 - 34 and snap["skeleton"]["frames"] > 0 and len(snap["skeleton"]["bodies"]) >= 1, snap["skeleton"]
        assert eng.report()["rejected_frames"] == 0


def test_the_static_motions_are_the_exporters_output_and_small(tmp_path):
    from app.evaluate import select_motions
    from app.sim.motions import export_motions

    files = sorted(MOTIONS.glob("*.ndjson"))
    assert len(files) >= 3
    export_motions(tmp_path, select_motions(None, ",".join(f.stem for f in files)))
    for f in files:
        assert f.stat().st_size < 300_000, f
        assert f.read_bytes() == (tmp_path / f.name).read_bytes(), (
            f"{f.name} differs from the exporter's: riskspace evaluate --export-motions static/motions --only "
            + ",".join(x.stem for x in files))


def test_recordings_are_ignored_by_git():
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    res = subprocess.run(["git", "check-ignore", "-q", "recordings/run-1.mcap"], cwd=ROOT)
    assert res.returncode == 0


def test_a_non_editable_install_ships_the_data_inside_its_namespace(tmp_path):
    """``pip install --target`` from a copy of the tracked files (what a fresh clone has), then
    import and locate everything from outside the repository."""
    src = tmp_path / "src"
    tracked = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout.split(b"\0")
    for rel in filter(None, tracked):
        p = Path(rel.decode())
        if (ROOT / p).is_file():
            (src / p).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / p, src / p)
    site = tmp_path / "site"
    res = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--quiet", "--target", str(site), str(src)],
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    assert not (site / "robot_description").exists() and not (site / "static").exists()  # nothing generic on top
    code = (
        "import json, importlib.util\n"
        "import app, app.data as d\n"
        "from app.robot.model import RobotModel, URDF_FILE\n"
        "from app.ui.app import help_markdown\n"
        "r = RobotModel()\n"
        "print(json.dumps({'app': app.__file__, 'static': str(d.STATIC_DIR), 'desc': str(d.DESCRIPTION_DIR),\n"
        "  'urdf': str(URDF_FILE), 'n': r.n, 'help': len(help_markdown()),\n"
        "  'motions': sorted(p.name for p in (d.STATIC_DIR / 'motions').glob('*.ndjson')),\n"
        "  'meshes': len(list((d.DESCRIPTION_DIR / 'meshes').glob('*.stl'))),\n"
        "  'generic': importlib.util.find_spec('robot_description') is not None}))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env={"PATH": "/usr/bin:/bin", "PYTHONPATH": str(site),
                                                                          "HOME": str(tmp_path), "NUMBA_CACHE_DIR": str(tmp_path / "nb")},
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    import json

    got = json.loads(out.stdout.strip().splitlines()[-1])
    inst = str(site / "app")
    assert got["app"].startswith(inst) and got["static"] == str(site / "app" / "static")
    assert got["desc"] == str(site / "app" / "robot_description") and got["urdf"].startswith(got["desc"])
    assert got["n"] == 6 and got["help"] > 1000 and got["meshes"] > 0 and not got["generic"]
    assert got["motions"] == sorted(p.name for p in MOTIONS.glob("*.ndjson"))
