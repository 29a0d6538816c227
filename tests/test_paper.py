"""The paper's §4.2 qualitative results on this arm, as assertions (riskspace reproduce)."""

import json

import pytest

from app.cli import main
from app.sim import paper


@pytest.fixture(scope="module")
def robot():
    from app.robot.model import RobotModel

    return RobotModel()


@pytest.fixture(scope="module")
def sim1(robot):
    return paper.sim1(robot)[0]


def test_sim1_boundary_layer_claims(sim1):
    c = sim1["claims"]
    assert c["larger sigma_thre converges to a larger risk"]["holds"]
    assert c["sigma_thre = 1e-1 never re-enters S_p"]["holds"]
    assert c["smaller sigma_thre re-enter S_p"]["holds"]
    # chattering grows as the layer thins (Fig. 5, sigma_thre = 1e-5)
    re = sim1["per_sigma_thre"]
    assert min(re["1e-05"]["Sp_reentries"]) > max(re["0.001"]["Sp_reentries"])
    assert all(m == 1 for v in re.values() for m in v["max_active_rows"])  # one-dimensional risk, as in the paper


def test_sim1_consistency_across_poses(sim1):
    assert sim1["initial_risk_norm"][0] == pytest.approx(sim1["initial_risk_norm"][1], rel=1e-12)
    assert sim1["claims"]["identical across poses in S_p with constant damping, up to O(dt) sampling error"]["holds"]
    d = sim1["max_risk_diff_in_Sp_constant_damping"]
    assert d["dt/5"] < 0.3 * d["dt"]  # first order in dt: it is the sampling, not the law
    # with the paper's b_f the poses differ (documented, not hidden)
    assert not sim1["claims"]["risk dynamics identical across poses in S_p (paper settings, b_f of (33) active)"]["holds"]


def test_sim2_singularity_and_activation_boundary(robot):
    m = paper.sim2(robot)[0]
    assert all(c["holds"] for c in m["claims"].values()), m["claims"]
    assert m["a"]["sigma_r_min_initial"] < 0.02  # started near the J_r singularity
    assert m["b"]["max_risk_norm"] < 1e-3  # r_+ stays near zero at the activation boundary
    assert m["a"]["max_joint_accel_rad_s2"] <= 120.0 + 1e-9  # the arm's limits (see sim2's docstring)


def test_sim3_vic_vs_baselines(robot):
    m = paper.sim3(robot)[0]
    assert all(c["holds"] for c in m["claims"].values()), m["claims"]
    assert m["VIC"]["min_distance_m"] > 0.3  # keeps (almost) the whole 34.67 cm buffer
    assert "0.0028" in m["note_lambda_36"]


def test_reproduce_cli_writes_json_and_png(tmp_path, monkeypatch):
    short = paper.sim2(duration_s=0.02)
    monkeypatch.setitem(paper.SIMS, "sim2", (lambda robot=None: short, paper.SIMS["sim2"][1]))
    assert main(["reproduce", "sim2", "--out", str(tmp_path)]) == 0
    m = json.loads((tmp_path / "sim2.json").read_text())
    assert "claims" in m and m["figures"] == ["sim2.png", "sim2.pdf"]
    png = (tmp_path / "sim2.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    assert (tmp_path / "sim2.pdf").read_bytes()[:4] == b"%PDF"


def test_reproduce_cli_rejects_unknown(capsys):
    assert main(["reproduce", "sim9", "--out", "/tmp/x"]) == 2
    assert "sim1, sim2, sim3, all" in capsys.readouterr().err


def test_bench_json(capsys):
    assert main(["bench", "--json", "--ticks", "300", "--fast-only"]) == 0
    r = json.loads(capsys.readouterr().out)[0]
    assert r["engine"] == "numba" and r["ticks"] == 300 and r["median_us"] > 0
    assert r["obstacle_capsules"] == 19 and r["pairs"]["joint_limit"] == 12
    assert r["mean_active_rows"].get("obstacle", 0) > 1  # the human is close: several active pairs
