"""The engine's configuration: rate, real time or headless, the simulated person or a live source,
stale tracking, the camera extrinsics and tighter joint limits (e.g. the drives file's)."""

from __future__ import annotations

from dataclasses import dataclass

from app.errors import ParamError


@dataclass(frozen=True)
class EngineConfig:
    rate_hz: float = 1000.0
    realtime: bool = True
    seed: int = 0
    scenario: str | None = "exp2"  # simulated person, or None for a live source
    source: str = "sim:exp2"  # description only (the CLI spec)
    stale_after_s: float = 0.2
    T_robot_camera: tuple | None = None  # 4x4 robot <- camera, as nested tuples
    autostart: bool = True
    noise_m: float = 0.0  # simulated sensor: Gaussian joint noise [m]
    latency_s: float = 0.0  # simulated sensor: the frame at t shows the pose at t - latency
    #: tighter joint limits (q_min, q_max, v_max, a_max tuples, NaN = the DH file's), e.g. the
    #: drives file's: the engine enforces the tighter of these and the DH file's
    joint_limits: tuple | None = None

    def __post_init__(self):
        if not (isinstance(self.rate_hz, (int, float)) and 10.0 <= self.rate_hz <= 50_000.0):
            raise ParamError("rate_hz", f"must be in [10, 50000] Hz, got {self.rate_hz!r}")
        if not (0.01 <= self.stale_after_s <= 10.0):
            raise ParamError("stale_after_s", f"must be in [0.01, 10] s, got {self.stale_after_s!r}")
