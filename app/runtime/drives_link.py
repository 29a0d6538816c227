"""What the drives use of the engine (a part of :class:`~app.runtime.engine.Engine`): the newest
robot state from the state buffer at any rate, the bumpless sync of the arming (the simulated arm
put at rest where the real one is), and the armed flag their arming path raises in the state
buffer (app.runtime.state_buffer), which the loop's command handling reads."""

from __future__ import annotations

import numpy as np

from app.errors import ParamError


class DrivesLink:
    """``robot_state``, ``sync_to`` and ``armed`` of the engine."""

    def robot_state(self) -> dict:
        """The newest (tick, t_s, q, qd, stale_braking), at any rate, without waiting on the loop."""
        return self.state_out.read()

    def sync_to(self, q_rad) -> dict:
        """Put the simulated arm at ``q_rad`` at rest (arming real drives: no jump). The joint
        vector must be finite and inside the limits."""
        q = np.asarray(q_rad, dtype=float)
        if q.shape != (self.robot.n,) or not np.all(np.isfinite(q)):
            raise ParamError("q_rad", f"need {self.robot.n} finite joint angles, got {q_rad!r}")
        if np.any(q < self.robot.q_min_rad) or np.any(q > self.robot.q_max_rad):
            raise ParamError("q_rad", "outside the joint limits: move the arm inside its limits before arming")

        def apply():
            self._end_steps()  # steps run faster than real time: none survives the drives' sync
            self.q = q.copy()
            self.qd = np.zeros(self.robot.n)
            self._state_jumped()
            self._record("/commands", {"action": "sync", "arg": q.tolist()})
            self.state_out.write(self.k, self.k * self.dt_s, self.q, self.qd, self._stale_braking)
            return {"tick": self.k, "q": self.q.tolist()}

        return self.submit(apply)

    @property
    def armed(self) -> bool:
        """The drives' armed flag (raised by their arming path through ``state_out``)."""
        return self.state_out.armed
