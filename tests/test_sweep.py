"""riskspace sweep (app.sweep): on a 2-worker LocalCluster and on a cluster given by address, every
row equals the serial what-if replay (app.runtime.replay) bit for bit; a broken recording's tasks
fail with their recording and grid point named while the rest finish; bad grids exit 2."""

from __future__ import annotations

import csv
import logging

import pytest

from app.cli import main
from app.errors import ParamError
from app.runtime.engine import Engine, EngineConfig
from app.runtime.replay import replay
from app.sweep.grid import grid_points, parse_grid, point_label
from app.sweep.outputs import pareto_front, write_outputs
from app.sweep.run import decide_shipping, fingerprint, flatten, run_sweep

GRID = ["dbar_C_m=0.25,0.4", "k_r=100,400"]


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """1 s of exp2 at 500 Hz: the person comes within 0.4 m, so the grid changes the outcome."""
    path = tmp_path_factory.mktemp("sweep") / "short.mcap"
    eng = Engine(EngineConfig(rate_hz=500.0, realtime=False, scenario="exp2", source="sim:exp2"))
    eng.start_recording(path)
    eng.run_ticks(500)
    assert eng.stop_recording()["error"] is None
    return path


@pytest.fixture(scope="module")
def serial(recording):
    points = grid_points(parse_grid(GRID))
    reports = [flatten(replay(recording, p).report) for p in points]
    assert len({tuple(sorted(r.items())) for r in reports}) > 1, "the grid must change the replays for the test to mean anything"
    return points, reports


def _same_as_serial(rows, recording, points, reports):
    assert [r["recording"] for r in rows] == [str(recording.resolve())] * len(points)
    for row, p, want in zip(rows, points, reports):
        assert row["error"] == ""
        assert {k: row[k] for k in p} == p
        assert {k: row[k] for k in want} == want  # exact: floats compared bit for bit


def test_grid_is_validated_by_the_parameter_table():
    axes = parse_grid(["k_r=100,400", "phi=paper,cubic"], "vic,tj")
    assert axes == {"k_r": [100.0, 400.0], "phi": ["paper", "cubic"], "controller": ["vic", "tj"]}
    pts = grid_points(axes)
    assert len(pts) == 8 and pts[0] == {"k_r": 100.0, "phi": "paper", "controller": "vic"}
    assert pts[1] == {"k_r": 100.0, "phi": "paper", "controller": "tj"}  # the last axis fastest
    assert point_label(pts[1]) == "k_r=100.0,phi=paper,controller=tj"
    for bad in (["bogus=1"], ["k_r=abc"], ["k_r=1e9"], ["k_r"], ["k_r="], ["k_r=1,1"], ["k_r=1", "k_r=2"]):
        with pytest.raises(ParamError):
            parse_grid(bad)
    with pytest.raises(ParamError):
        parse_grid(["controller=vic"], "tj")
    assert grid_points({}) == [{}]


def test_bad_grid_is_one_line_and_exit_2(recording, tmp_path, capsys):
    assert main(["sweep", str(recording), "--grid", "sigma=1", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("riskspace sweep: sigma: unknown parameter") and "\n" not in err
    assert main(["sweep", str(tmp_path / "missing.mcap"), "--grid", "k_r=100", "--out", str(tmp_path), "--workers", "0"]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_two_worker_local_cluster_matches_four_serial_replays(recording, serial):
    points, reports = serial
    res = run_sweep([recording], points, workers=2, processes=False)
    assert res.shipped == {str(recording.resolve()): "path"}
    _same_as_serial(res.rows, recording, points, reports)
    assert res.seconds_per_replay > 0


def test_address_given_cluster_path_and_bytes_and_a_failing_recording(recording, serial, tmp_path):
    from distributed import LocalCluster

    points, reports = serial
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(b"not an mcap file at all")
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=False, protocol="tcp", host="127.0.0.1",
                      dashboard_address=None, silence_logs=logging.ERROR) as cluster:
        address = cluster.scheduler_address
        assert address.startswith("tcp://127.0.0.1:")
        auto = run_sweep([recording, broken], points, scheduler=address)
        forced = run_sweep([recording], points, scheduler=address, ship="bytes")
        assert cluster.scheduler.workers  # the cluster outlives the sweeps: they only connect to it
    # the workers share this filesystem and see the same bytes: auto ships by path
    assert auto.shipped[str(recording.resolve())] == "path" and forced.shipped[str(recording.resolve())] == "bytes"
    _same_as_serial(auto.rows[:4], recording, points, reports)
    _same_as_serial(forced.rows, recording, points, reports)
    failed = auto.rows[4:]
    assert len(failed) == 4 and len(auto.failed) == 4
    for row, p in zip(failed, points):
        assert row["error"].startswith(f"{broken.resolve()} at {point_label(p)}: RecordingError")


def test_shipping_decision():
    fp = (10, "ab")
    assert decide_shipping(fp, [fp, fp]) == "path"
    assert decide_shipping(fp, [fp, None]) == "bytes"  # one worker cannot open it
    assert decide_shipping(fp, [fp, (10, "cd")]) == "bytes"  # another file under that name
    assert decide_shipping(fp, []) == "bytes" and decide_shipping(None, [fp]) == "bytes"


def test_fingerprint_is_size_and_sha256(tmp_path):
    import hashlib

    p = tmp_path / "x"
    p.write_bytes(b"abc")
    assert fingerprint(str(p)) == (3, hashlib.sha256(b"abc").hexdigest())
    assert fingerprint(str(tmp_path / "none")) is None


def test_pareto_front_oracle():
    pts = [(0.1, 0.2), (0.2, 0.3), (0.15, 0.1), (0.3, 0.3), (0.05, 0.05), (0.2, 0.3)]
    # brute force: i is on the front iff nobody has error <= and clearance >= with one strict
    want = [i for i, (e, c) in enumerate(pts)
            if not any(e2 <= e and c2 >= c and (e2, c2) != (e, c) for e2, c2 in pts)]
    assert sorted(pareto_front(pts)) == want == [0, 1, 4, 5]
    assert pareto_front(pts)[0] == 4  # by increasing error


def test_cli_serial_writes_csv_that_reads_back_exactly_and_figures(recording, serial, tmp_path, capsys):
    _, reports = serial
    out = tmp_path / "out"
    assert main(["sweep", str(recording), "--grid", GRID[0], "--grid", GRID[1], "--workers", "0", "--quiet",
                 "--out", str(out)]) == 0
    assert "4 replays (1 recordings x 4 grid points)" in capsys.readouterr().out
    with open(out / "sweep.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 4
    for row, want in zip(rows, reports):
        for k, v in want.items():
            assert row[k] == (repr(v) if isinstance(v, float) else str(v)), k
            if isinstance(v, float):
                assert float(row[k]) == v
    assert (out / "clearance_vs_tracking.png").stat().st_size > 5000
    assert (out / "heatmap_dbar_C_m_k_r.png").stat().st_size > 5000


def test_outputs_survive_failed_rows(tmp_path):
    from app.sweep.run import SweepResult

    rows = [{"recording": "a", "k_r": 1.0, "min_distance_m": 0.3, "tracking_error_rms_m": 0.1, "error": ""},
            {"recording": "b", "k_r": 1.0, "error": "b at k_r=1.0: RecordingError: bad"}]
    paths = write_outputs(SweepResult(rows, ["k_r"]), tmp_path)
    text = (tmp_path / "sweep.csv").read_text().splitlines()
    assert text[0] == "recording,k_r,min_distance_m,tracking_error_rms_m,error" and text[2].endswith("RecordingError: bad")
    assert paths["heatmaps"] == []  # one axis: no pair


def test_an_unreachable_scheduler_is_a_clear_error(recording, monkeypatch):
    import socket

    from app.errors import RiskspaceError
    from app.sweep import run as sweep_run

    monkeypatch.setattr(sweep_run, "CONNECT_TIMEOUT_S", 1.0)
    with socket.socket() as s:  # a port nobody listens on: bound, never listening
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        with pytest.raises(RiskspaceError, match=f"cannot reach the Dask scheduler at tcp://127.0.0.1:{port}"):
            run_sweep([recording], [{}], scheduler=f"tcp://127.0.0.1:{port}")


def test_parquet_reads_back_the_rows(tmp_path):
    pq = pytest.importorskip("pyarrow.parquet")
    from app.sweep.outputs import write_parquet

    rows = [{"recording": "a", "k_r": 100.0, "min_distance_m": 0.1 + 0.2, "error": ""},
            {"recording": "b", "k_r": 400.0, "min_distance_m": None, "error": "b at k_r=400.0: boom"}]
    table = pq.read_table(write_parquet(rows, tmp_path / "s.parquet"))
    assert table.to_pylist() == rows
