"""The ``skel/1`` skeleton frame as riskspace holds it (DESIGN §5).

On the wire (a UDP datagram, an NDJSON line or an API body), one JSON object per frame::

    {"schema": "skel/1", "t": 12.345, "sensor": "kinect_v1", "units": "m", "frame": "camera",
     "bodies": [{"id": 1, "joints": [[x, y, z, state], ...]}]}

``sensor`` in kinect_v1 (20 joints, NUI order), kinect_v2 (25, JointType order), azure_kinect
(32); ``units`` m | mm; ``frame`` camera | robot; ``state`` 0 not tracked, 1 inferred,
2 tracked. Parsing and validation live in :mod:`app.skeleton.format`; everything downstream
sees only validated :class:`SkeletonFrame` objects.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SCHEMA = "skel/1"
SENSORS = ("kinect_v1", "kinect_v2", "azure_kinect")
UNITS = ("m", "mm")
UNIT_SCALE_TO_M = {"m": 1.0, "mm": 1e-3}
FRAMES = ("camera", "robot")
NOT_TRACKED, INFERRED, TRACKED = 0, 1, 2


@dataclass(frozen=True)
class Body:
    id: int
    joints: np.ndarray  # (J, 3) float, in the frame's units and frame, as received
    state: np.ndarray  # (J,) int8: 0 not tracked, 1 inferred, 2 tracked


@dataclass(frozen=True)
class SkeletonFrame:
    t_s: float  # the sender's timestamp [s]
    sensor: str
    units: str
    frame: str
    bodies: tuple[Body, ...]

    def to_json(self) -> dict:
        """The frame back in its wire form (what recordings store)."""
        return {
            "schema": SCHEMA,
            "t": self.t_s,
            "sensor": self.sensor,
            "units": self.units,
            "frame": self.frame,
            "bodies": [
                {"id": b.id, "joints": [[float(x), float(y), float(z), int(s)] for (x, y, z), s in zip(b.joints, b.state)]}
                for b in self.bodies
            ],
        }
