"""``riskspace replay RUN --set k=v``: the original and the what-if report side by side.

The oracle of each column is an independent replay (:func:`app.runtime.replay.replay`): the
original is the recording replayed with its own parameters (bit for bit the recorded run), the
what-if with the override; the difference column is what-if minus original.
"""

from __future__ import annotations

import json
import math

import pytest

from app.cli import main
from app.runtime.replay import flatten, replay


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    path = tmp_path_factory.mktemp("whatif") / "exp2.mcap"  # Experiment 2: the person reaches for the arm
    assert main(["record", "--duration", "3.0", "--out", str(path), "--quiet", "--rate", "500"]) == 0
    return path


def _parse_table(text: str) -> dict[str, tuple[str, str, str, bool]]:
    rows = {}
    lines = text.splitlines()
    head = next(i for i, ln in enumerate(lines) if ln.split()[:4] == ["field", "original", "what-if", "difference"])
    for ln in lines[head + 2:]:
        if not ln.startswith(("*", " ")) or len(ln.split()) != 4 + ln.startswith("*"):
            break
        changed = ln.startswith("*")
        name, a, b, d = ln[1:].split()
        rows[name] = (a, b, d, changed)
    return rows


def test_what_if_prints_both_reports_side_by_side_and_writes_both(run, tmp_path, capsys):
    out = tmp_path / "whatif.json"
    capsys.readouterr()
    assert main(["replay", str(run), "--quiet", "--set", "k_r=100", "--report", str(out)]) == 0
    text = capsys.readouterr().out
    original = replay(run).report
    what_if = replay(run, {"k_r": 100.0}).report
    assert original != what_if  # k_r changes Experiment 2's avoidance

    rows = _parse_table(text)
    flat_a, flat_b = flatten(original), flatten(what_if)
    assert set(rows) == set(flat_a) | set(flat_b)
    n_changed = 0
    for name, (a, b, d, changed) in rows.items():
        x, y = flat_a[name], flat_b[name]
        if isinstance(x, (int, float)) and not isinstance(x, bool):
            assert math.isclose(float(a), x, rel_tol=1e-5, abs_tol=1e-12), name
            assert math.isclose(float(b), y, rel_tol=1e-5, abs_tol=1e-12), name
            assert math.isclose(float(d), y - x, rel_tol=1e-3, abs_tol=1e-12), name
            assert changed == (x != y), name
        n_changed += changed
    assert n_changed >= 2
    assert "identical bit for bit" in text  # the original column is the recorded run

    both = json.loads(out.read_text())
    assert both["original"] == original and both["what_if"] == what_if and both["overrides"] == {"k_r": 100.0}
    for name, x in flat_a.items():
        d = flatten(both["difference"])[name]
        if isinstance(x, (int, float)) and not isinstance(x, bool):
            assert d == flat_b[name] - x, name


def test_a_plain_replay_still_prints_and_writes_one_report(run, tmp_path, capsys):
    out = tmp_path / "plain.json"
    capsys.readouterr()
    assert main(["replay", str(run), "--quiet", "--report", str(out)]) == 0
    assert "identical bit for bit" in capsys.readouterr().out
    rep = json.loads(out.read_text())
    assert "original" not in rep and rep["ticks"] == 1500
