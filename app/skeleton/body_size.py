"""Is a body person-sized? Its stature estimated from its tracked long limb bones, the
``body_size`` check of :func:`app.skeleton.format.parse_frame`.

Body size rule (posture- and occlusion-robust): bone lengths do not change with posture, so the
estimate uses the four long limb segments every sensor has -- upper arm (shoulder-elbow),
forearm (elbow-wrist), thigh (hip-knee), shank (knee-ankle) -- each divided by its typical
fraction of stature (:data:`STATURE_FRACTIONS`, Drillis & Contini 1966 as tabulated in Winter,
*Biomechanics and Motor Control of Human Movement*: 0.186, 0.146, 0.245, 0.246), and takes the
median over the bones whose two ends are both *tracked* (state 2; inferred joints are guesses
and are not used). A crouching or sitting person keeps their bone lengths, so they are judged
like a standing one; a person seen only from the waist up (or only one arm: upper arm +
forearm) is judged from what is visible; fewer than two such bones tracked: not judged. A frame
is refused if any of its bodies is implausible (the whole frame: a units mix-up affects every
body). Kinect joint centres carry a few cm of error (and its hip joints sit a little above the
anatomical ones, lengthening the thighs), so an adult's estimate scatters by ~10-20 %: inside
the bounds' margins (a 1.75 m adult is 3.5x the lower bound, a 2.1 m one still ~15 % under the
upper) while a units mix-up is off by 1000x.
"""

from __future__ import annotations

import numpy as np

from app.skeleton.frame import UNIT_SCALE_TO_M
from app.skeleton.joints import SENSOR_MAPS

MIN_BODY_HEIGHT_M = 0.5  # a small child; a 2 mm "person" (metres sent as mm) is far below
MAX_BODY_HEIGHT_M = 2.5
MIN_SIZE_BONES = 2  # tracked long limb bones needed to judge a body's size
STATURE_FRACTIONS = {"upper_arm": 0.186, "forearm": 0.146, "thigh": 0.245, "shank": 0.246}


def _size_bones():
    out = {}
    for sensor, m in SENSOR_MAPS.items():
        sel = [(a, b, STATURE_FRACTIONS[c]) for (a, b), c in zip(m.bones, m.limbs) if c in STATURE_FRACTIONS]
        out[sensor] = (np.array([a for a, _, _ in sel]), np.array([b for _, b, _ in sel]), np.array([f for _, _, f in sel]))
    return out


_SIZE_BONES = _size_bones()  # sensor -> (parent idx, child idx, stature fraction) of the long limb bones


def body_height_m(joints, state, sensor: str, units: str = "m") -> float | None:
    """A body's stature [m] estimated from its tracked long limb bones (the module docstring):
    the median of ``length / STATURE_FRACTIONS[limb]`` over the upper arms, forearms, thighs
    and shanks whose both ends are tracked (state 2); None when fewer than
    :data:`MIN_SIZE_BONES` are (not enough to judge). ``joints`` (J, 3) in ``units``."""
    ia, ib, frac = _SIZE_BONES[sensor]
    st = np.asarray(state)
    ok = (st[ia] == 2) & (st[ib] == 2)
    if int(np.count_nonzero(ok)) < MIN_SIZE_BONES:
        return None
    p = np.asarray(joints, dtype=float)
    lengths = np.linalg.norm(p[ia[ok]] - p[ib[ok]], axis=1) * UNIT_SCALE_TO_M[units]
    return float(np.median(lengths / frac[ok]))


__all__ = ["body_height_m", "MIN_BODY_HEIGHT_M", "MAX_BODY_HEIGHT_M", "MIN_SIZE_BONES", "STATURE_FRACTIONS"]
