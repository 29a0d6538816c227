"""Strict parsing and validation of ``skel/1`` frames (the wire contract of
:mod:`app.skeleton.frame`), their compact serialisation, and a reject counter for sources.

Everything a source receives goes through :func:`parse_frame`; anything that does not match
the contract exactly is refused with a :class:`FrameError` whose ``reason`` is one of
:data:`REASONS` (stable, machine-usable: sources count rejects per reason) and whose message
names the bad field and, where there is a closed set, the valid choices.

Rules (beyond "a JSON object with exactly the keys schema, t, sensor, units, frame, bodies"):

* ``schema == "skel/1"``; ``t`` a finite number [s] (the sender's clock);
* ``sensor`` / ``units`` / ``frame`` from :data:`app.skeleton.frame.SENSORS` / ``UNITS`` /
  ``FRAMES``;
* ``bodies`` a list of at most :data:`MAX_BODIES` objects with exactly ``id`` and ``joints``;
  ``id`` an int (not a bool) in ``[0, 2**64)`` (Kinect v2 tracking ids are 64-bit), unique;
* ``joints`` exactly the sensor's joint count (20 / 25 / 32), each ``[x, y, z, state]``: x, y, z
  numbers (int or float, not bool), finite, ``|c| <= MAX_COORD_M`` after unit conversion
  (10 m, i.e. 10000 in mm); ``state`` an int (not bool, not 2.0) in {0, 1, 2};
* NaN / Infinity literals (which Python's json accepts) and numbers that overflow to inf
  (``1e400``) are ``non_finite``; duplicate keys in an object are ``duplicate_key``;
* input longer than ``max_bytes`` (default :data:`MAX_FRAME_BYTES`; UDP sources pass
  :data:`MAX_DATAGRAM_BYTES`) is ``oversized`` -- checked before decoding;
* every body must have a plausible size (``body_size``, see :func:`body_height_m`): its
  stature estimated from its *tracked* long limb bones must lie in
  [:data:`MIN_BODY_HEIGHT_M`, :data:`MAX_BODY_HEIGHT_M`] (0.5-2.5 m). This catches metres
  declared as millimetres (a 2 mm person) and garbage coordinates; a body with fewer than
  :data:`~app.skeleton.body_size.MIN_SIZE_BONES` such bones tracked is not judged (accepted).
  The rule, and why it is robust to posture and occlusion: :mod:`app.skeleton.body_size`.

Not checked here (stateful, per sender): the ordering of ``t`` -- the sources refuse a ``t``
that is not newer than the last one accepted from the same sender and sensor
(``duplicate_t`` / ``out_of_order``, see :mod:`app.skeleton.intake`).
"""

from __future__ import annotations

import json
import math
import threading
import time
from dataclasses import dataclass

import numpy as np

from app.errors import RiskspaceError
from app.skeleton.body_size import MAX_BODY_HEIGHT_M, MIN_BODY_HEIGHT_M, body_height_m
from app.skeleton.frame import FRAMES, SCHEMA, SENSORS, UNIT_SCALE_TO_M, UNITS, Body, SkeletonFrame
from app.skeleton.joints import JOINT_COUNTS

MAX_DATAGRAM_BYTES = 65507  # largest UDP payload over IPv4
MAX_FRAME_BYTES = 256 * 1024  # one NDJSON line or one API body
MAX_BODIES = 6  # Kinect v1/v2 track at most 6 people
MAX_COORD_M = 10.0  # |x|, |y|, |z| bound [m]; no Kinect sees farther than ~8 m
MAX_BODY_ID = 2**64  # ids in [0, MAX_BODY_ID)
STATES = (0, 1, 2)

TOP_KEYS = ("schema", "t", "sensor", "units", "frame", "bodies")
BODY_KEYS = ("id", "joints")

REASONS = (
    "bad_json",  # not UTF-8 / not JSON / not a JSON object
    "oversized",  # more than max_bytes
    "duplicate_key",  # the same key twice in one JSON object
    "unknown_field",  # a key the contract does not have
    "missing_field",  # a key the contract requires is absent
    "schema",  # schema != "skel/1"
    "t",  # timestamp not a finite number
    "sensor",  # unknown sensor
    "units",  # unknown units
    "frame",  # unknown frame
    "bodies",  # bodies not a list, a body not an object, or too many bodies
    "body_id",  # id not a non-negative int
    "duplicate_body",  # the same id twice in one frame
    "joint_count",  # joints not a list of the sensor's joint count
    "joint_value",  # a joint not [x, y, z, state] of the right types / state not in {0,1,2}
    "non_finite",  # NaN or inf anywhere
    "out_of_range",  # a coordinate beyond MAX_COORD_M
    "body_size",  # a body's estimated stature outside [MIN_BODY_HEIGHT_M, MAX_BODY_HEIGHT_M]
    "duplicate_t",  # t equal to the last accepted t of the same sender+sensor (sources)
    "out_of_order",  # t older than the last accepted t of the same sender+sensor (sources)
)

# Datagrams the sources drop before or instead of delivering them (counted like rejects, by
# these codes; see app.skeleton.intake): not a problem with the frame itself.
DROP_REASONS = (
    "superseded",  # a newer frame of the same sender+sensor replaced it before delivery
    "rate",  # the sender exceeded its datagram budget (dropped before decoding)
    "not_allowed",  # the sender is not in the source's allow-list
    "senders",  # too many distinct senders at once (the source's bounded table is full)
    "kernel",  # dropped by the kernel before the source read it: the socket's receive buffer was full
)

assert tuple(JOINT_COUNTS) == SENSORS, "joints.SENSOR_MAPS and frame.SENSORS disagree"


class FrameError(RiskspaceError, ValueError):
    """A ``skel/1`` frame was refused. ``reason`` is one of :data:`REASONS`; ``field`` the JSON
    path of the offending value (e.g. ``bodies[0].joints[3][2]``), or "" for the whole input."""

    def __init__(self, reason: str, message: str, field: str = ""):
        if reason not in REASONS:
            raise ValueError(f"FrameError reason {reason!r} is not one of {', '.join(REASONS)}")
        super().__init__(f"skel/1 frame rejected ({reason}): {message}")
        self.reason = reason
        self.field = field
        self._message = message

    def __reduce__(self):  # picklable across the engine process boundary
        return (type(self), (self.reason, self._message, self.field))


# ------------------------------------------------------------------------------ parsing
def _reject_constant(name: str):
    raise FrameError("non_finite", f"JSON literal {name} is not allowed (numbers must be finite)")


def _no_duplicate_keys(pairs):
    d = {}
    for k, v in pairs:
        if k in d:
            raise FrameError("duplicate_key", f"key {k!r} appears twice in one object", k)
        d[k] = v
    return d


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _choices(values) -> str:
    return ", ".join(repr(v) for v in values)


def _check_keys(obj: dict, keys: tuple[str, ...], where: str) -> None:
    for k in obj:
        if k not in keys:
            raise FrameError(
                "unknown_field", f"{where}unknown field {str(k)[:40]!r}; valid fields: {_choices(keys)}", f"{where}{k}"
            )
    for k in keys:
        if k not in obj:
            raise FrameError("missing_field", f"{where}missing field {k!r}; required fields: {_choices(keys)}", f"{where}{k}")


def _decode(data: bytes | str, max_bytes: int) -> dict:
    if isinstance(data, (bytes, bytearray, memoryview)):
        raw = bytes(data)
        if len(raw) > max_bytes:
            raise FrameError("oversized", f"{len(raw)} bytes, more than the {max_bytes} allowed")
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise FrameError("bad_json", f"not UTF-8 ({exc.reason} at byte {exc.start})") from None
    else:
        text = data
        # a str's UTF-8 length is at least len(text); only encode when it could be too long
        if len(text) > max_bytes or (4 * len(text) > max_bytes and len(text.encode("utf-8", "replace")) > max_bytes):
            raise FrameError("oversized", f"more than the {max_bytes} bytes allowed")
    try:
        obj = json.loads(text, parse_constant=_reject_constant, object_pairs_hook=_no_duplicate_keys)
    except FrameError:
        raise
    except (ValueError, RecursionError) as exc:  # JSONDecodeError, int-too-long, nesting
        msg = f"{exc.msg} at line {exc.lineno} column {exc.colno}" if isinstance(exc, json.JSONDecodeError) else str(exc)[:120]
        raise FrameError("bad_json", f"not valid JSON: {msg}") from None
    if not isinstance(obj, dict):
        raise FrameError("bad_json", f"expected a JSON object, got a JSON {_json_type(obj)}")
    return obj


def _json_type(v) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "boolean"
    if isinstance(v, (int, float)):
        return "number"
    if isinstance(v, str):
        return "string"
    if isinstance(v, (list, tuple)):
        return "array"
    if isinstance(v, dict):
        return "object"
    return type(v).__name__


def _parse_joints(joints, count: int, limit: float, where: str) -> tuple[np.ndarray, np.ndarray]:
    f = f"{where}.joints"
    if not isinstance(joints, (list, tuple)):
        raise FrameError("joint_count", f"{f} must be an array of {count} [x, y, z, state], got a {_json_type(joints)}", f)
    if len(joints) != count:
        raise FrameError("joint_count", f"{f} has {len(joints)} joints; this sensor has exactly {count}", f)
    xyz = np.empty((count, 3))
    state = np.empty(count, dtype=np.int8)
    for j, row in enumerate(joints):
        if not isinstance(row, (list, tuple)) or len(row) != 4:
            raise FrameError("joint_value", f"{f}[{j}] must be [x, y, z, state], got {_short(row)}", f"{f}[{j}]")
        for c in range(3):
            v = row[c]
            if not _is_number(v):
                raise FrameError("joint_value", f"{f}[{j}][{c}] must be a number, got a {_json_type(v)} {_short(v)}", f"{f}[{j}][{c}]")
            try:
                v = float(v)
            except OverflowError:  # an int too big for a double
                raise FrameError("out_of_range", f"{f}[{j}][{c}] = {_short(row[c])} is beyond +-{limit:g}", f"{f}[{j}][{c}]") from None
            if not math.isfinite(v):
                raise FrameError("non_finite", f"{f}[{j}][{c}] is {v} (coordinates must be finite)", f"{f}[{j}][{c}]")
            if abs(v) > limit:
                raise FrameError(
                    "out_of_range", f"{f}[{j}][{c}] = {v:g} is beyond +-{limit:g} ({MAX_COORD_M:g} m)", f"{f}[{j}][{c}]"
                )
            xyz[j, c] = v
        s = row[3]
        if not _is_int(s) or s not in STATES:
            raise FrameError(
                "joint_value",
                f"{f}[{j}][3] (state) must be an integer 0 (not tracked), 1 (inferred) or 2 (tracked), got {_short(s)}",
                f"{f}[{j}][3]",
            )
        state[j] = s
    xyz.flags.writeable = False
    state.flags.writeable = False
    return xyz, state


def _short(v) -> str:
    r = repr(v)
    return r if len(r) <= 40 else r[:37] + "..."


def _check_top(obj: dict) -> tuple[float, str, str]:
    _check_keys(obj, TOP_KEYS, "")

    if obj["schema"] != SCHEMA:
        raise FrameError("schema", f"schema {_short(obj['schema'])} is not supported; valid: {SCHEMA!r}", "schema")
    t = obj["t"]
    if not _is_number(t):
        raise FrameError("t", f"t must be a number [s], got a {_json_type(t)} {_short(t)}", "t")
    try:
        t = float(t)
    except OverflowError:
        raise FrameError("t", "t is too large for a double", "t") from None
    if not math.isfinite(t):
        raise FrameError("t", f"t is {t} (must be finite)", "t")
    for key, valid in (("sensor", SENSORS), ("units", UNITS), ("frame", FRAMES)):
        if not isinstance(obj[key], str) or obj[key] not in valid:
            raise FrameError(key, f"{key} {_short(obj[key])} is unknown; valid: {_choices(valid)}", key)
    return t, obj["sensor"], obj["units"]


def parse_frame(data: bytes | str | dict, max_bytes: int = MAX_FRAME_BYTES, *, check_size: bool = True) -> SkeletonFrame:
    """Validate one ``skel/1`` frame (raw bytes, a str, or an already-decoded dict) and return
    it as a :class:`SkeletonFrame` (joint arrays read-only, in the frame's own units and
    frame). Raises :class:`FrameError` on anything outside the contract (including an
    implausible body size, see the module docstring; ``check_size=False`` skips that one check,
    for frames that were already accepted once -- e.g. a recording's, which may hold simulated
    people with an arbitrary ``noise_m`` that were never checked)."""
    obj = data if isinstance(data, dict) else _decode(data, max_bytes)
    t, sensor, units = _check_top(obj)
    count = JOINT_COUNTS[sensor]
    limit = MAX_COORD_M / UNIT_SCALE_TO_M[units]

    bodies_in = obj["bodies"]
    if not isinstance(bodies_in, (list, tuple)):
        raise FrameError("bodies", f"bodies must be an array of body objects, got a {_json_type(bodies_in)}", "bodies")
    if len(bodies_in) > MAX_BODIES:
        raise FrameError("bodies", f"{len(bodies_in)} bodies, at most {MAX_BODIES} allowed", "bodies")
    bodies = []
    seen: set[int] = set()
    for i, b in enumerate(bodies_in):
        where = f"bodies[{i}]"
        if not isinstance(b, dict):
            raise FrameError("bodies", f"{where} must be an object {{id, joints}}, got a {_json_type(b)}", where)
        _check_keys(b, BODY_KEYS, f"{where}.")
        bid = b["id"]
        if not _is_int(bid) or not 0 <= bid < MAX_BODY_ID:
            raise FrameError("body_id", f"{where}.id must be an integer in [0, 2**64), got {_short(bid)}", f"{where}.id")
        if bid in seen:
            raise FrameError("duplicate_body", f"{where}.id {bid} appears twice in this frame (ids must be unique)", f"{where}.id")
        seen.add(bid)
        xyz, state = _parse_joints(b["joints"], count, limit, where)
        height = body_height_m(xyz, state, sensor, units) if check_size else None
        if height is not None and not MIN_BODY_HEIGHT_M <= height <= MAX_BODY_HEIGHT_M:
            hint = " (metres sent as units 'mm'?)" if height < MIN_BODY_HEIGHT_M and units == "mm" else ""
            raise FrameError(
                "body_size",
                f"{where} (id {bid}) is {height:.3g} m tall judging by its tracked limb bones; a person is "
                f"{MIN_BODY_HEIGHT_M:g}-{MAX_BODY_HEIGHT_M:g} m{hint}",
                where,
            )
        bodies.append(Body(id=int(bid), joints=xyz, state=state))
    return SkeletonFrame(t_s=t, sensor=sensor, units=units, frame=obj["frame"], bodies=tuple(bodies))


def frame_to_bytes(frame: SkeletonFrame) -> bytes:
    """The frame as compact UTF-8 JSON (no spaces, shortest round-trip floats); validated, so
    what it returns always parses back to an equal frame. Raises :class:`FrameError`."""
    obj = frame.to_json()
    parse_frame(obj)
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode("utf-8")


# ------------------------------------------------------------------------- reject counter
@dataclass(frozen=True)
class RejectStats:
    accepted: int
    rejected: int
    by_reason: dict[str, int]
    last_reason: str | None
    last_message: str | None
    last_time_s: float | None  # on the counter's clock (time.time by default)

    def to_json(self) -> dict:
        return {
            "accepted": self.accepted,
            "rejected": self.rejected,
            "by_reason": dict(self.by_reason),
            "last_reason": self.last_reason,
            "last_message": self.last_message,
            "last_time_s": self.last_time_s,
        }


class RejectCounter:
    """Thread-safe tally of accepted and rejected frames, per reason, with the last error.

    Sources call :meth:`parse` (parse + count) or :meth:`reject` / :meth:`accept` themselves;
    the status page reads :meth:`snapshot`. ``clock`` gives the time stamped on the last error
    (default ``time.time``, wall clock, for humans reading the status)."""

    def __init__(self, clock=time.time):
        self._clock = clock
        self._lock = threading.Lock()
        self._accepted = 0
        self._by_reason: dict[str, int] = {}
        self._last: tuple[str, str, float] | None = None

    def parse(self, data: bytes | str | dict, max_bytes: int = MAX_FRAME_BYTES) -> SkeletonFrame | None:
        """:func:`parse_frame`, counting the outcome; None (and a counted reject) on error."""
        try:
            frame = parse_frame(data, max_bytes)
        except FrameError as exc:
            self.reject(exc)
            return None
        self.accept()
        return frame

    def reject(self, error: FrameError | str, message: str | None = None, *, n: int = 1, remember: bool = True) -> None:
        """Count ``n`` rejects (default one): a FrameError, or a reason string (any short code,
        e.g. one of :data:`DROP_REASONS`) and a message. ``remember=False`` counts without
        replacing the last error shown (for high-volume drops such as ``superseded``, which
        would otherwise hide the last real error)."""
        if n <= 0:
            return
        if isinstance(error, FrameError):
            reason, msg = error.reason, str(error) if message is None else message
        else:
            reason, msg = str(error), message or str(error)
        now = self._clock() if remember else None
        with self._lock:
            self._by_reason[reason] = self._by_reason.get(reason, 0) + n
            if remember:
                self._last = (reason, msg, now)

    def accept(self, n: int = 1) -> None:
        with self._lock:
            self._accepted += n

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self._by_reason.values())

    @property
    def accepted(self) -> int:
        with self._lock:
            return self._accepted

    def count(self, reason: str) -> int:
        with self._lock:
            return self._by_reason.get(reason, 0)

    def snapshot(self) -> RejectStats:
        with self._lock:
            last = self._last or (None, None, None)
            return RejectStats(self._accepted, sum(self._by_reason.values()), dict(self._by_reason), *last)

    def reset(self) -> None:
        with self._lock:
            self._accepted = 0
            self._by_reason.clear()
            self._last = None


def merge_reject_json(*parts: dict) -> dict:
    """Sum several :meth:`RejectStats.to_json` dicts (e.g. the loop process's counter and the
    server process's, where the sources count): ``accepted``, ``rejected`` and ``by_reason``
    add up; ``last_*`` come from the part with the latest ``last_time_s``. Missing keys count
    as zero / None, so a partial dict (``{"by_reason": {"queue_full": 3}}``) can be merged in."""
    accepted = rejected = 0
    by_reason: dict[str, int] = {}
    last = {"last_reason": None, "last_message": None, "last_time_s": None}
    for p in parts:
        if not p:
            continue
        br = p.get("by_reason") or {}
        accepted += int(p.get("accepted", 0) or 0)
        rejected += int(p.get("rejected", sum(br.values())) or 0)
        for k, v in br.items():
            by_reason[k] = by_reason.get(k, 0) + int(v)
        if p.get("last_reason") is not None:
            t = p.get("last_time_s")
            if last["last_reason"] is None or (t is not None and (last["last_time_s"] is None or t >= last["last_time_s"])):
                last = {k: p.get(k) for k in last}
    return {"accepted": accepted, "rejected": rejected, "by_reason": by_reason, **last}
