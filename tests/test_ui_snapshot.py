"""The typed snapshot (issue 10) the UI draws from: :class:`app.runtime.contracts.Snapshot`.

Its wire form is the ``GET /api/state`` body as it was (every key kept, ``tick`` included), it
reads back into the same record (the loop's process sends it that way), and its labels are the
truth: the skeleton source names the scenario loaded now, a simulated person is never stale."""

from __future__ import annotations

import json

import numpy as np
import pytest

from app.runtime.contracts import ActivePair, Snapshot
from app.runtime.engine import Engine, EngineConfig

# the keys GET /api/state carried before the snapshot was typed (they all stay)
WIRE_KEYS = {"t_s", "tick", "running", "stepping", "controller", "task", "scenario", "q", "qd", "loop", "skeleton",
             "stale_braking", "human", "recording", "params", "region", "region_words", "sigma", "sigma_min", "psi",
             "fault", "ssm_margin_m", "ssm_scale", "b_f", "saturated", "saturation", "r_plus_norm", "min_distance_m",
             "min_self_distance_m", "active", "tool_m", "target_m", "tracking_error_m"}
SKELETON_KEYS = {"source", "frame_age_s", "stale", "bodies", "frames", "rejected"}
PAIR_KEYS = {"pair", "robot_capsule", "other", "kind", "kind_name", "r", "r_plus", "x_robot", "x_other"}


def _engine(scenario="exp2"):
    return Engine(EngineConfig(rate_hz=500, realtime=False, scenario=scenario, source=f"sim:{scenario}"))


def test_the_wire_form_keeps_every_key_and_reads_back():
    eng = _engine()
    eng.running = True
    seen_pairs = 0
    for _ in range(30):
        eng.run_ticks(60)
        snap = eng.snapshot()
        assert isinstance(snap, Snapshot)
        wire = snap.to_json()
        assert WIRE_KEYS <= set(wire) and SKELETON_KEYS <= set(wire["skeleton"]) and wire["tick"] == snap.tick
        assert {"a", "b", "radius", "labels"} == set(wire["human"])
        for row in wire["active"]:
            assert PAIR_KEYS == set(row)
        seen_pairs += len(wire["active"])
        text = json.dumps(wire, allow_nan=False)  # strict JSON, as the API sends it
        back = Snapshot.from_json(json.loads(text))
        assert back.to_json() == wire  # the same record after the round trip (the loop's pipe)
        assert back.tick == snap.tick and np.array_equal(back.q_rad, snap.q_rad)
        assert all(isinstance(a, ActivePair) for a in back.active)
        assert snap["tick"] == snap.tick and snap.get("region") == snap.region  # read-only mapping access
    assert seen_pairs > 0


def test_a_snapshot_before_any_result_omits_the_result_fields():
    wire = _engine().snapshot().to_json()
    assert wire["tick"] == 0 and "active" not in wire and "tool_m" not in wire
    snap = Snapshot.from_json(wire)
    assert snap.active is None and snap.tool_m is None and snap.to_json() == wire


def test_the_skeleton_source_follows_the_scenario_and_a_simulated_person_is_never_stale():
    eng = _engine("exp2")
    eng.running = False
    assert eng.snapshot().skeleton.source == "sim:exp2"
    eng.load_scenario("walkby")
    eng.run_ticks(200)  # paused: held, and no frame of walkby yet
    sk = eng.snapshot().skeleton
    assert sk.source == "sim:walkby" and sk.state == "simulated" and not sk.stale and sk.frames == 0
    assert eng.snapshot().scenario == "walkby"
    eng.running = True
    eng.run_ticks(400)
    sk = eng.snapshot().skeleton
    assert sk.state == "simulated" and not sk.stale and sk.frames > 0


@pytest.mark.realtime
def test_api_state_is_the_snapshot_wire_form(tmp_path):
    import httpx

    from app.api.server import ApiServer, create_app

    eng = _engine()
    eng.running = True
    eng.run_ticks(300)
    api = ApiServer(create_app(eng, tmp_path), "127.0.0.1", 0).start()
    try:
        body = httpx.get(f"{api.url}/api/state", timeout=10.0).json()
        assert body == json.loads(json.dumps(eng.snapshot().to_json()))
        assert body["tick"] == eng.snapshot().tick > 0
    finally:
        api.stop()
