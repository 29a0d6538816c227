"""First start: the kernels' compile is announced with progress, and a warm start says nothing.

The subprocess test compiles every kernel for real in an empty ``NUMBA_CACHE_DIR`` (~20-60 s on
a loaded machine), then starts again on the filled cache.
"""

from __future__ import annotations

import io
import json

from app.runtime import first_start as fs
from tests.test_cli import ROOT, _env, cli


def test_a_cold_cache_prints_the_notice_and_progress_then_a_warm_one_is_silent(tmp_path):
    env = _env(NUMBA_CACHE_DIR=str(tmp_path / "numba"))
    args = ("record", "--duration", "0.05", "--out", tmp_path / "r.mcap", "--quiet")
    cold = cli(*args, cwd=tmp_path, env=env, timeout=600)
    assert cold.returncode == 0, cold.stderr[-3000:]
    assert fs.NOTICE in cold.stderr and "kernels:" in cold.stderr, cold.stderr
    assert cold.stderr.index(fs.NOTICE) < cold.stderr.index("kernels:")
    warm = cli(*args, cwd=tmp_path, env=env, timeout=300)
    assert warm.returncode == 0, warm.stderr[-3000:]
    assert "compiling" not in warm.stderr and "kernels:" not in warm.stderr, warm.stderr
    assert json.loads(warm.stdout[warm.stdout.index("{"):warm.stdout.rindex("}") + 1])["ticks"] == 50


def _fake_compile(monkeypatch, tmp_path, names=("_kernels.f-1.py311.nbi", "_kernels.g-9.py311.nbi")):
    """numba's layout, written by a stand-in compile: index files in the folder's cache subfolder."""
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    folder = fs._kernel_folders()[0]
    import hashlib

    sub = tmp_path / f"{folder.name}_{hashlib.sha1(str(folder).encode()).hexdigest()}"

    def compile_():
        sub.mkdir(parents=True, exist_ok=True)
        for n in names:
            (sub / n).write_bytes(b"x")

    return sub, compile_


def test_the_marker_lists_what_numba_wrote_and_a_missing_file_means_cold(monkeypatch, tmp_path):
    sub, compile_ = _fake_compile(monkeypatch, tmp_path)
    assert not fs.kernels_warm()
    out = io.StringIO()
    assert fs.ensure_kernels(stream=out, warm_up=compile_) is True
    assert out.getvalue().startswith(fs.NOTICE) and "kernels:" in out.getvalue()
    assert fs.kernels_warm() and {p.name for p in fs.index_files()} == {"_kernels.f-1.py311.nbi", "_kernels.g-9.py311.nbi"}
    calls = []
    out = io.StringIO()
    assert fs.ensure_kernels(stream=out, warm_up=lambda: calls.append(1)) is False
    assert out.getvalue() == "" and calls == []  # warm: no print, no warm-up at all
    next(sub.glob("*.nbi")).unlink()  # numba's cache lost a kernel: compile again, and say so
    assert not fs.kernels_warm()


def test_a_cache_filled_elsewhere_loads_quietly(monkeypatch, tmp_path):
    """Index files already there (e.g. the tests filled the cache) and a quick warm-up: no notice."""
    sub, compile_ = _fake_compile(monkeypatch, tmp_path)
    compile_()
    out = io.StringIO()
    assert fs.ensure_kernels(stream=out, warm_up=lambda: None, quiet_s=30.0) is False
    assert out.getvalue() == "" and fs.kernels_warm()


def test_the_estimate_counts_the_cached_kernels_of_the_sources():
    n = fs.expected_kernels()
    src = (ROOT / "app" / "control" / "_kernels.py").read_text()
    assert 1 <= src.count("@njit(") - src.count('inline="always"') <= n
