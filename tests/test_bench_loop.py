"""``riskspace bench --loop``: the live loop as ``serve`` runs it reports the DESIGN §5 keys.

Real time by nature (an engine process, the API, three polling clients for 2 s): the values are
checked for sanity only, never against timing thresholds (speed is what the benchmark measures).
"""

from __future__ import annotations

import json
import math

import pytest

from app.bench_loop import KEYS, aggregate
from app.cli import main


@pytest.mark.realtime
def test_bench_loop_json_has_the_design_keys_and_sane_values(capsys):
    assert main(["bench", "--loop", "--seconds", "2", "--ticks", "1000", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    for key in KEYS:
        assert key in res, key
        assert isinstance(res[key], float) and math.isfinite(res[key]), (key, res[key])
    assert 0 < res["loop.tick_us_p50"] <= res["loop.tick_us_p99"]
    assert 0.0 <= res["loop.overrun_ratio"] <= 1.0
    assert res["loop.jitter_us_p99"] >= 0.0
    assert res["kernel_median_us"] > 0
    assert res["loop.ticks"] > 0 and res["loop.rate_hz"] == 1000.0
    assert res["clients"] == 3 and res["api.requests"] > 0 and res["api.errors"] == 0
    assert res["loop.process"] == "own process"


def test_aggregate_uses_counter_differences_and_whole_windows():
    def loop(ticks, overruns, p50, p99, jit):
        return {"ticks": ticks, "overruns": overruns, "late_ticks": 0, "long_ticks": overruns, "rate_hz": 1000.0,
                "tick_us_p50": p50, "tick_us_p99": p99, "jitter_us_p50": 10.0, "jitter_us_p99": jit,
                "_read_s": ticks / 1000.0}

    loops = [loop(500, 7, 900.0, 9000.0, 9000.0),  # start-up: before the run's first full window
             loop(1500, 7, 100.0, 200.0, 50.0), loop(2600, 8, 110.0, 300.0, 60.0), loop(4700, 9, 120.0, 400.0, 70.0)]
    r = aggregate(loops, window_ticks=2000)
    assert r["loop.ticks"] == 4200 and r["loop.overruns"] == 2
    assert r["loop.overrun_ratio"] == pytest.approx(2 / 4200)
    assert r["loop.windows"] == 2  # 2600 (>= 500 + 2000) and 4700 (>= 2600 + 2000)
    assert r["loop.tick_us_p50"] == pytest.approx(115.0)
    assert r["loop.tick_us_p99"] == pytest.approx(350.0) and r["loop.tick_us_p99_worst_window"] == 400.0
    assert r["loop.jitter_us_p99"] == pytest.approx(65.0)
    assert r["loop.achieved_rate_hz"] == pytest.approx(1000.0)
    with pytest.raises(ValueError):
        aggregate([])
