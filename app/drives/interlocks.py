"""The interlocks: each a small function that looks at one thing and returns the
:class:`StopCause` that stops the arm, or None.

On the engine's side (the streamer asks, every cycle): the control loop stalling, the skeleton
stale for longer than its grace, a non-finite command, the engine failing. On the drives' side
(the hardware asks, at every answer): a drive not answering or answering an error, its port
vanishing, a following error past its limit, a fault bit, noise on a line. The other stops are
requested (``disarm``, ``estop``, ``shutdown``) or an internal error.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.drives.protocol.errors import DriveError, DriveTimeout, PortLost


@dataclass(frozen=True)
class StopCause:
    kind: str  # disarm | estop | shutdown | loop_stall | skeleton_stale | drive_timeout | drive_error | drive_fault
    #            | line_noise | following_error | port_lost | engine_error | internal_error
    message: str
    joint: str | None = None
    port: str | None = None


# ------------------------------------------------------------------------------ the engine's side
def engine_failed(exc: BaseException) -> StopCause:
    return StopCause("engine_error", f"robot_state() failed: {exc!r}")


def loop_stall(tick, unchanged_s: float, watchdog_s: float) -> StopCause | None:
    """The control loop's ``tick``/``seq`` has not advanced for ``unchanged_s``."""
    if unchanged_s <= watchdog_s:
        return None
    return StopCause("loop_stall", f"control loop stalled: tick {tick} unchanged for {unchanged_s * 1e3:.0f} ms "
                                   f"(watchdog {watchdog_s * 1e3:g} ms)")


def skeleton_stale(stale_s: float | None, grace_s: float) -> StopCause | None:
    """The engine has been braking on a stale skeleton for ``stale_s`` (None: it is not)."""
    if stale_s is None or stale_s <= grace_s:
        return None
    return StopCause("skeleton_stale", f"skeleton stale, engine braking for {stale_s:.2f} s (grace {grace_s:g} s)")


def bad_command(q: np.ndarray) -> StopCause | None:
    if np.all(np.isfinite(q)):
        return None
    return StopCause("engine_error", f"non-finite joint command {q.tolist()}")


# ------------------------------------------------------------------------------ the drives' side
def answer_failed(exc: DriveError, port: str, joint: str | None) -> StopCause:
    """No answer in time, an error answer, a garbled one, or the port failing."""
    if isinstance(exc, PortLost):
        return StopCause("port_lost", f"port {port} failed: {exc}", joint, port)
    if isinstance(exc, DriveTimeout):
        return StopCause("drive_timeout", str(exc), joint, port)
    return StopCause("drive_error", str(exc), joint, port)


def bad_answer(cfg, query: str, answer: str, port: str) -> StopCause:
    """A read-back that is not a number."""
    return StopCause("drive_error", f"{cfg.label}: {query} answered {answer!r}", cfg.joint, port)


def following_error(cfg, q_cmd: float, q_meas: float) -> StopCause | None:
    ferr = q_cmd - q_meas
    if abs(ferr) <= cfg.max_following_error_rad:
        return None
    return StopCause("following_error", f"{cfg.label}: following error {ferr:+.4f} rad exceeds "
                                        f"{cfg.max_following_error_rad:g} rad (commanded {q_cmd:+.4f}, measured {q_meas:+.4f})",
                     cfg.joint, cfg.port)


def drive_fault(cfg, status, port: str) -> StopCause | None:
    """A fault bit in the drive's ``OST``."""
    if not status.faults:
        return None
    return StopCause("drive_fault", f"{cfg.label} reports {', '.join(status.faults)} (OST {status.raw})", cfg.joint, port)


def line_noise(port: str, noise_bytes: int, joints: list[str]) -> StopCause | None:
    """Bytes of noise around the answers since the last look: the line cannot be trusted."""
    if not noise_bytes:
        return None
    return StopCause("line_noise", f"{port}: {noise_bytes} byte(s) of line noise around the answers of {', '.join(joints)} "
                                   "(wrong baud, cable or interference): the line cannot be trusted",
                     joints[0] if len(joints) == 1 else None, port)
