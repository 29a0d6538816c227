"""The scene's moving primitives, each one viser node updated through instance or point properties.

viser 1.1.1 has no capsule primitive, and a capsule of radius r and length L is not a scaled copy
of a unit capsule. :class:`CapsuleSet` is therefore two instanced meshes: an open unit cylinder
scaled (r, r, L) and a unit hemisphere scaled r at each end (oriented outwards), which meet at the
equator without overlapping (so semi-transparent capsules shade evenly). :class:`Segments` is a
set of line segments in one node, :class:`Ball` a sphere. Unused instances and segments collapse
to a point inside the robot's pedestal. Nothing here moves a node's own pose (see
:class:`app.ui.scene.ArmView` for why).
"""

from __future__ import annotations

import numpy as np

PARK = np.array([0.0, 0.0, 0.3])  # unused instances and segments collapse here (inside the pedestal)


def srgb_to_linear(rgb) -> np.ndarray:
    """Per-instance and per-vertex colours reach three.js as *linear* values (``Color.setRGB``),
    so a colour picked in sRGB would show washed out: convert it first."""
    c = np.asarray(rgb, dtype=float) / 255.0
    lin = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    return np.clip(np.round(lin * 255.0), 0, 255).astype(np.uint8)


def quat_z_to(u: np.ndarray) -> np.ndarray:
    """(N, 3) unit vectors -> (N, 4) wxyz quaternions rotating +z onto them (shortest arc)."""
    u = np.asarray(u, dtype=float)
    w = 1.0 + u[:, 2]
    q = np.stack([w, -u[:, 1], u[:, 0], np.zeros(u.shape[0])], axis=1)
    flip = w < 1e-9  # u = -z: half turn about x
    q[flip] = (0.0, 1.0, 0.0, 0.0)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def capsule_instances(a: np.ndarray, b: np.ndarray, r: np.ndarray):
    """Instance transforms of capsules (a_i, b_i, r_i): the cylinder (positions, wxyzs, (N, 3)
    scales) and the 2N end caps (positions, wxyzs, (2N, 3) scales)."""
    a = np.asarray(a, dtype=float).reshape(-1, 3)
    b = np.asarray(b, dtype=float).reshape(-1, 3)
    r = np.asarray(r, dtype=float).reshape(-1)
    d = b - a
    L = np.linalg.norm(d, axis=1)
    u = np.where(L[:, None] > 1e-9, d / np.maximum(L, 1e-12)[:, None], np.array([0.0, 0.0, 1.0]))
    q = quat_z_to(u)
    q_flip = quat_z_to(-u)
    cyl = ((a + b) / 2.0, q, np.stack([r, r, L], axis=1))
    caps = (np.vstack([b, a]), np.vstack([q, q_flip]), np.repeat(np.concatenate([r, r])[:, None], 3, axis=1))
    return cyl, caps


def unit_cylinder(segments: int = 24):
    """Open cylinder, radius 1, z in [-0.5, 0.5], outward faces."""
    th = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    ring = np.stack([np.cos(th), np.sin(th)], axis=1)
    v = np.vstack([np.column_stack([ring, np.full(segments, -0.5)]), np.column_stack([ring, np.full(segments, 0.5)])])
    f = []
    for k in range(segments):
        k1 = (k + 1) % segments
        f.append((k, k1, segments + k1))
        f.append((k, segments + k1, segments + k))
    return v.astype(np.float32), np.array(f, dtype=np.uint32)


def unit_hemisphere(segments: int = 24, rings: int = 8):
    """Hemisphere z >= 0, radius 1, outward faces; its equator matches :func:`unit_cylinder`."""
    th = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    verts = []
    for j in range(rings):  # j = 0 is the equator
        phi = (np.pi / 2) * j / rings
        verts.append(np.column_stack([np.cos(th) * np.cos(phi), np.sin(th) * np.cos(phi), np.full(segments, np.sin(phi))]))
    verts.append(np.array([[0.0, 0.0, 1.0]]))
    v = np.vstack(verts)
    pole = v.shape[0] - 1
    f = []
    for j in range(rings - 1):
        for k in range(segments):
            k1 = (k + 1) % segments
            a, b = j * segments + k, j * segments + k1
            c, d = (j + 1) * segments + k1, (j + 1) * segments + k
            f.append((a, b, c))
            f.append((a, c, d))
    top = (rings - 1) * segments
    for k in range(segments):
        f.append((top + k, top + (k + 1) % segments, pole))
    return v.astype(np.float32), np.array(f, dtype=np.uint32)


class _Shown:
    """Shown or hidden as one: every viser node of the primitive (``_nodes()``) follows ``visible``."""

    _visible: bool

    def _nodes(self) -> tuple:
        raise NotImplementedError

    @property
    def visible(self) -> bool:
        return self._visible

    @visible.setter
    def visible(self, v: bool):
        self._visible = bool(v)
        for h in self._nodes():
            h.visible = self._visible


class CapsuleSet(_Shown):
    """Up to ``capacity`` capsules as two instanced meshes; grows (re-creates) when needed."""

    def __init__(self, scene, name: str, capacity: int, rgb, opacity: float | None, visible: bool = True):
        self._scene = scene
        self.name = name
        self._rgb = srgb_to_linear(rgb)
        self._opacity = opacity
        self._visible = visible
        self.capacity = 0
        self._cyl = self._caps = None
        self._key = self._rgb_key = None
        self._create(capacity)

    def _create(self, capacity: int):
        for h in (self._cyl, self._caps):
            if h is not None:
                h.remove()
        self.capacity = capacity
        cv, cf = unit_cylinder()
        hv, hf = unit_hemisphere()
        park = np.tile(PARK, (capacity, 1))
        ident = np.tile([1.0, 0.0, 0.0, 0.0], (capacity, 1))
        zero = np.zeros((capacity, 3))
        common = dict(opacity=self._opacity, cast_shadow=False, receive_shadow=False, lod="off", visible=self._visible)
        self._cyl = self._scene.add_batched_meshes_simple(
            f"{self.name}/cylinders", cv, cf, batched_wxyzs=ident, batched_positions=park, batched_scales=zero,
            batched_colors=np.tile(np.asarray(self._rgb, np.uint8), (capacity, 1)), **common)
        self._caps = self._scene.add_batched_meshes_simple(
            f"{self.name}/caps", hv, hf, batched_wxyzs=np.vstack([ident, ident]), batched_positions=np.vstack([park, park]),
            batched_scales=np.vstack([zero, zero]), batched_colors=np.tile(np.asarray(self._rgb, np.uint8), (2 * capacity, 1)),
            **common)

    def _nodes(self):
        return (self._cyl, self._caps)

    def update(self, a, b, r, rgb: np.ndarray | None = None):
        a = np.asarray(a, dtype=float).reshape(-1, 3)
        b = np.asarray(b, dtype=float).reshape(-1, 3)
        r = np.asarray(r, dtype=float).reshape(-1)
        n = a.shape[0]
        key = (a.tobytes(), b.tobytes(), r.tobytes())
        if n > self.capacity:
            self._create(max(n, 2 * self.capacity))
            self._key = self._rgb_key = None
        if rgb is not None:
            rgb = np.asarray(rgb, np.uint8)
            if rgb.tobytes() != self._rgb_key:
                self._rgb_key = rgb.tobytes()
                col = np.tile(np.asarray(self._rgb, np.uint8), (self.capacity, 1))
                col[:n] = srgb_to_linear(rgb)
                self._cyl.batched_colors = col
                self._caps.batched_colors = np.vstack([col, col])
        if key == self._key:
            return  # nothing moved (paused): send nothing
        self._key = key
        C = self.capacity
        (cp, cq, cs), (hp, hq, hs) = capsule_instances(a, b, r)
        pos = np.tile(PARK, (C, 1))
        quat = np.tile([1.0, 0.0, 0.0, 0.0], (C, 1))
        scl = np.zeros((C, 3))
        pos[:n], quat[:n], scl[:n] = cp, cq, cs
        hpos = np.tile(PARK, (2 * C, 1))
        hquat = np.tile([1.0, 0.0, 0.0, 0.0], (2 * C, 1))
        hscl = np.zeros((2 * C, 3))
        hpos[:n], hquat[:n], hscl[:n] = hp[:n], hq[:n], hs[:n]  # b ends
        hpos[C : C + n], hquat[C : C + n], hscl[C : C + n] = hp[n:], hq[n:], hs[n:]  # a ends
        self._cyl.batched_positions = pos.astype(np.float32)
        self._cyl.batched_wxyzs = quat.astype(np.float32)
        self._cyl.batched_scales = scl.astype(np.float32)
        self._caps.batched_positions = hpos.astype(np.float32)
        self._caps.batched_wxyzs = hquat.astype(np.float32)
        self._caps.batched_scales = hscl.astype(np.float32)


class Segments(_Shown):
    """Up to ``capacity`` line segments in one node; unused segments collapse to a point."""

    def __init__(self, scene, name: str, capacity: int, rgb, thickness_px: float, visible: bool = True):
        self._scene = scene
        self.name = name
        self._rgb = srgb_to_linear(rgb)
        self._thickness = thickness_px
        self._visible = visible
        self.capacity = 0
        self._h = None
        self._key = self._rgb_key = None
        self._create(capacity)

    def _create(self, capacity: int):
        if self._h is not None:
            self._h.remove()
        self.capacity = capacity
        self._h = self._scene.add_line_segments(
            self.name, np.tile(PARK, (capacity, 2, 1)).astype(np.float32),
            np.tile(self._rgb, (capacity, 2, 1)), thickness=self._thickness, thickness_units="screen", visible=self._visible)

    def _nodes(self):
        return (self._h,)

    def update(self, p0: np.ndarray, p1: np.ndarray, rgb: np.ndarray | None = None):
        p0 = np.asarray(p0, dtype=float).reshape(-1, 3)
        p1 = np.asarray(p1, dtype=float).reshape(-1, 3)
        n = p0.shape[0]
        if n > self.capacity:
            self._create(max(n, 2 * self.capacity))
            self._key = self._rgb_key = None
        C = self.capacity
        key = p0.tobytes() + p1.tobytes()
        if key != self._key:
            self._key = key
            pts = np.tile(PARK, (C, 2, 1))
            pts[:n, 0], pts[:n, 1] = p0, p1
            self._h.points = pts.astype(np.float32)
        if rgb is not None:
            rgb = np.asarray(rgb, np.uint8)
            if rgb.tobytes() != self._rgb_key:
                self._rgb_key = rgb.tobytes()
                col = np.tile(self._rgb, (C, 2, 1))
                lin = srgb_to_linear(rgb)
                col[:n] = lin.reshape(n, -1, 3) if lin.ndim > 1 else lin
                self._h.colors = col.astype(np.uint8)  # must be reassigned as a uint8 array (viser 1.1.1)


class Ball:
    """A sphere posed, like everything that moves, through an instance property (see ArmView)."""

    def __init__(self, scene, name: str, radius_m: float, rgb):
        import trimesh

        m = trimesh.creation.icosphere(subdivisions=2, radius=radius_m)
        self.handle = scene.add_batched_meshes_simple(name, m.vertices.astype(np.float32), m.faces.astype(np.uint32),
                                                      batched_wxyzs=np.array([[1.0, 0.0, 0.0, 0.0]]),
                                                      batched_positions=PARK[None, :],
                                                      batched_colors=srgb_to_linear(rgb)[None, :], lod="off",
                                                      cast_shadow=False, receive_shadow=False)
        self._last = None

    def move(self, x_m):
        x = tuple(float(v) for v in x_m)
        if x != self._last:
            self._last = x
            self.handle.batched_positions = np.asarray(x, dtype=np.float32)[None, :]

    @property
    def position(self) -> tuple:
        return tuple(float(v) for v in np.asarray(self.handle.batched_positions).reshape(-1, 3)[0])
