"""The 3D scene: the arm, its capsules, the people, the risk directions, the task.

Every node is created once in :class:`SceneView.__init__`; :meth:`SceneView.update` only assigns
properties of existing nodes (batched: all capsules of a kind are one instanced mesh, all risk
directions one line-segment set), so a frame is a handful of small array messages. The caller
wraps a frame in ``server.atomic()``. Everything that moves — the arm's meshes, its capsules, the
people, the risk lines, the tool and target — is posed through instance or point properties,
never through a node's own pose, so the browser applies one update in one commit (see
:class:`ArmView`); :attr:`SceneView.tick` is the tick of the snapshot on screen.

The primitives (capsule sets, segment sets, balls) are in :mod:`app.ui.primitives`.

Colours: a person's capsule is grey until one of its pairs is active, then yellow -> red with
its highest risk r_i (5); the robot's capsules are tinted the same way. The risk directions (the
paper's light-blue lines of Fig. 8) join the two witness points of every active pair.
"""

from __future__ import annotations

import re
from collections import deque
from pathlib import Path

import numpy as np

from app.ui.primitives import (
    PARK,
    Ball,
    CapsuleSet,
    Segments,
    capsule_instances,
    quat_z_to,
    srgb_to_linear,
)

__all__ = ["ArmView", "SceneView", "capsule_instances", "pair_risks", "quat_z_to", "risk_rgb", "srgb_to_linear"]

# colours [RGB 0-255]
PERSON_RGB = (150, 162, 185)
ROBOT_CAPSULE_RGB = (120, 170, 230)
BUFFER_RGB = (90, 170, 255)
RISK_LINE_RGB = (90, 190, 255)  # the paper's light blue (Fig. 8)
SELF_LINE_RGB = (190, 140, 255)
TARGET_RGB = (40, 170, 80)
TOOL_RGB = (235, 120, 30)

_OBSTACLE_RE = re.compile(r"^obstacle(\d+)$")


def risk_rgb(r: np.ndarray, base=PERSON_RGB) -> np.ndarray:
    """(N,) risks (NaN = not active) -> (N, 3) uint8: ``base`` when inactive, yellow -> red with r."""
    r = np.asarray(r, dtype=float)
    out = np.tile(np.asarray(base, dtype=float), (r.shape[0], 1))
    act = np.isfinite(r)
    if act.any():
        s = np.clip(r[act], 0.0, 1.0)[:, None]
        lo, hi = np.array([250.0, 215.0, 60.0]), np.array([225.0, 30.0, 30.0])
        out[act] = lo + (hi - lo) * s
    return np.clip(out, 0, 255).astype(np.uint8)  # sRGB; the sets convert


class ArmView:
    """The arm's visual meshes from the URDF (yourdfpy loads them, with their colours), posed from
    the UI's own pinocchio model at the snapshot's q.

    **One pose on screen.** Each mesh is a one-instance batched mesh whose pose is an instance
    property, exactly like the capsules, the people and the risk lines — not a scene frame's
    pose. viser's browser applies a frame's pose in the render loop the moment the message
    arrives, but instance properties one React commit later: posing the meshes through frames
    drew them a frame ahead of the capsules (tens of centimetres on a slow, software-rendered
    page while the arm moves; tests/test_ui_sync.py). Through the same properties, the whole
    update lands in one commit.

    (``viser.extras.ViserUrdf`` poses nested joint frames; its ``update_cfg`` also costs ~2.5 ms
    a frame here, which an in-process control loop feels through the GIL. This costs ~0.5 ms.)"""

    def __init__(self, server, robot, urdf_path: Path, root: str = "/robot"):
        import pinocchio as pin
        import yourdfpy

        self._pin = pin
        self.robot = robot
        self._data = robot.model.createData()
        urdf = yourdfpy.URDF.load(str(urdf_path), build_scene_graph=True, load_meshes=True,
                                  filename_handler=lambda fname: str(Path(urdf_path).parent / fname))
        scene = server.scene
        self.root = scene.add_frame(root, show_axes=False)  # never moves: the visibility toggle
        self.meshes = []  # (pinocchio frame id, batched-mesh handle), one per URDF geometry
        graph = urdf.scene.graph
        one = np.array([[1.0, 0.0, 0.0, 0.0]])
        for geom_name, mesh in urdf.scene.geometry.items():
            link = graph.transforms.parents[geom_name]
            fid = robot.model.getFrameId(link)
            if fid >= len(robot.model.frames):
                continue  # a link pinocchio does not know: skip it rather than draw it wrong
            m = mesh.copy()
            m.apply_transform(urdf.get_transform(geom_name, link))  # into the link's frame
            rgb = srgb_to_linear(_mesh_rgb(m))[None, :]
            # a plain (non-metallic) material in the URDF's colour: trimesh's glTF export makes
            # it metallic, which renders near black without an environment map
            h = scene.add_batched_meshes_simple(f"{root}/{_node(geom_name)}", m.vertices.astype(np.float32),
                                                m.faces.astype(np.uint32), batched_wxyzs=one, batched_positions=PARK[None, :],
                                                batched_colors=rgb, lod="off", cast_shadow=True, receive_shadow=False)
            self.meshes.append((fid, h))
        self._last_q = None

    @property
    def visible(self) -> bool:
        return self.root.visible

    @visible.setter
    def visible(self, v: bool):
        self.root.visible = bool(v)

    def update(self, q: np.ndarray):
        """Pose every mesh at q (nothing is sent when q did not change)."""
        if self._last_q is not None and np.array_equal(q, self._last_q):
            return
        self._last_q = q.copy()
        pin = self._pin
        pin.framesForwardKinematics(self.robot.model, self._data, q)
        for fid, h in self.meshes:
            M = self._data.oMf[fid]
            x, y, z, w = pin.Quaternion(M.rotation).coeffs()
            h.batched_wxyzs = np.array([[w, x, y, z]], dtype=np.float32)
            h.batched_positions = np.asarray(M.translation, dtype=np.float32)[None, :]

    def capsules_world(self, q: np.ndarray):
        """Capsule end points in the world at q, from the same pinocchio evaluation as the meshes."""
        pin = self._pin
        pin.forwardKinematics(self.robot.model, self._data, q)
        caps = self.robot.capsules
        R = np.array([self._data.oMi[int(i)].rotation for i in caps.link])
        t = np.array([self._data.oMi[int(i)].translation for i in caps.link])
        a = np.einsum("cij,cj->ci", R, caps.a_link_m) + t
        b = np.einsum("cij,cj->ci", R, caps.b_link_m) + t
        return a, b


def _mesh_rgb(mesh) -> tuple[int, int, int]:
    try:
        c = np.asarray(mesh.visual.face_colors)[0][:3]
        return int(c[0]), int(c[1]), int(c[2])
    except (AttributeError, IndexError, TypeError, ValueError):
        return (200, 140, 60)


def _node(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]", "_", name)


def pair_risks(active, labels, robot_index: dict, n_human: int, n_robot: int):
    """From the snapshot's active pairs (:class:`app.runtime.contracts.ActivePair`): the highest
    risk of every person capsule and robot capsule (NaN = none active), the risk directions
    (witness point to witness point, with their colours) and the highest-risk pair
    ``(r, x_robot, x_other, name)`` or None.

    ``robot_capsule`` names a robot capsule (``link5#0``); ``other`` a person's bone (matched
    against the snapshot's ``human.labels``) or ``obstacle<j>``, another robot capsule for a self
    pair, ``upper_limit`` for a joint limit (no witness points); ``kind`` says which. No label is
    parsed but the ``obstacle<j>`` fallback for unlabelled obstacles."""
    label_index = {str(lb): i for i, lb in enumerate(labels)}
    risk_h = np.full(n_human, np.nan)
    risk_r = np.full(n_robot, np.nan)
    p0, p1, cols = [], [], []
    best = None
    for row in active:
        r = row.r
        if r is None or not np.isfinite(r):
            continue
        kind = row.kind
        if kind in (0, 1):
            i = robot_index.get(row.robot_capsule)
            if i is not None:
                risk_r[i] = np.fmax(risk_r[i], r)
            j = label_index.get(row.other)
            if j is None:
                m = _OBSTACLE_RE.match(row.other)
                j = int(m.group(1)) if m else None
            if j is not None and j < n_human and kind == 0:
                risk_h[j] = np.fmax(risk_h[j], r)
            else:
                i = robot_index.get(row.other)
                if i is not None:
                    risk_r[i] = np.fmax(risk_r[i], r)
        xr, xo = row.x_robot_m, row.x_other_m
        if xr is not None and xo is not None:
            p0.append(xr)
            p1.append(xo)
            cols.append(RISK_LINE_RGB if kind == 0 else SELF_LINE_RGB)
            if best is None or r > best[0]:
                best = (r, xr, xo, row.label)
    return risk_h, risk_r, p0, p1, cols, best


class SceneView:
    """Creates the scene once; :meth:`update` applies one snapshot."""

    TRAIL_POINTS = 150  # ~5 s of target/tool path at 30 Hz

    def __init__(self, server, robot, urdf_path: Path | None = None):
        from app.robot.model import URDF_FILE

        self.server = server
        self.robot = robot  # the UI's own RobotModel (pinocchio data is not shared with the loop)
        scene = server.scene
        scene.set_up_direction("+z")
        # lights instead of an HDR environment map: in a software-rendered browser (CI, remote
        # desktops) the map's prefiltering stalls the page for seconds; these look alike
        scene.configure_environment_map(None)
        scene.add_light_hemisphere("/lights/sky", sky_color=(255, 255, 255), ground_color=(120, 115, 110), intensity=1.6)
        scene.add_light_ambient("/lights/ambient", intensity=0.5)
        server.initial_camera.position = (1.05, -1.8, 1.45)
        server.initial_camera.look_at = (0.55, 0.0, 0.85)
        scene.add_grid("/floor", width=4.0, height=4.0, cell_size=0.25, section_size=1.0, position=(0.5, 0.0, 0.0),
                       shadow_opacity=0.2)
        self.arm = ArmView(server, robot, Path(urdf_path or URDF_FILE))
        caps = robot.capsules
        self._caps_index = {name: i for i, name in enumerate(caps.names)}
        C = len(caps.names)
        self.robot_capsules = CapsuleSet(scene, "/capsules/robot", C, ROBOT_CAPSULE_RGB, opacity=0.28)
        self.buffer = CapsuleSet(scene, "/capsules/buffer", C, BUFFER_RGB, opacity=0.08, visible=False)
        self.human = CapsuleSet(scene, "/capsules/human", 40, PERSON_RGB, opacity=0.92)
        self.risk = Segments(scene, "/risk/directions", 64, RISK_LINE_RGB, thickness_px=5.0)
        self.target_trail = Segments(scene, "/task/target_path", self.TRAIL_POINTS - 1, TARGET_RGB, thickness_px=2.0)
        self.tool_trail = Segments(scene, "/task/tool_path", self.TRAIL_POINTS - 1, TOOL_RGB, thickness_px=2.0)
        self.target = Ball(scene, "/task/target", 0.018, TARGET_RGB)
        self.tool = Ball(scene, "/task/tool", 0.012, TOOL_RGB)
        self.risk_label = scene.add_label("/risk/label", "", position=tuple(PARK), visible=False, anchor="bottom-left",
                                          font_screen_scale=0.9)
        self._trail_target: deque = deque(maxlen=self.TRAIL_POINTS)
        self._trail_tool: deque = deque(maxlen=self.TRAIL_POINTS)
        self._last_tick = None
        self.tick = None  # the tick of the snapshot the scene shows now
        self.snapshot = None  # ... and that snapshot

    # ------------------------------------------------------------------ toggles
    def show_capsules(self, on: bool):
        self.robot_capsules.visible = on

    def show_buffer(self, on: bool):
        self.buffer.visible = on

    def show_meshes(self, on: bool):
        self.arm.visible = on

    def show_trails(self, on: bool):
        self.target_trail.visible = on
        self.tool_trail.visible = on

    # ------------------------------------------------------------------ one frame
    def clear_trails(self):
        self._trail_target.clear()
        self._trail_tool.clear()
        for seg in (self.target_trail, self.tool_trail):
            seg.update(np.zeros((0, 3)), np.zeros((0, 3)))

    def update(self, snap) -> bool:
        """Draw one :class:`~app.runtime.contracts.Snapshot`: the meshes, the capsules, the people,
        the risk lines, the label and the task, all from it (the caller wraps this in
        ``server.atomic()``). Returns False (nothing drawn) for a snapshot without a pose."""
        q = np.asarray(snap.q_rad, dtype=float)
        if q.shape != (self.robot.n,):
            return False
        if self._last_tick is not None and snap.tick < self._last_tick:  # reset / scenario change
            self.clear_trails()
        self._last_tick = snap.tick
        self.arm.update(q)
        ra, rb = self.arm.capsules_world(q)
        rr = self.robot.capsules.radius_m
        dbar_c = float(snap.params.get("dbar_C_m", 0.25))

        human = snap.human
        n_h = human.count
        ha, hb, hr = human.a_m[:n_h], human.b_m[:n_h], human.radius_m[:n_h]

        risk_h, risk_r, p0, p1, cols, best = pair_risks(snap.active or (), human.labels, self._caps_index, n_h, rr.shape[0])

        self.robot_capsules.update(ra, rb, rr, risk_rgb(risk_r, ROBOT_CAPSULE_RGB))
        if self.buffer.visible:
            self.buffer.update(ra, rb, rr + dbar_c)
        self.human.update(ha, hb, hr, risk_rgb(risk_h))
        if p0:
            c = np.asarray(cols, np.uint8)
            self.risk.update(np.asarray(p0), np.asarray(p1), np.stack([c, c], axis=1))
        else:
            self.risk.update(np.zeros((0, 3)), np.zeros((0, 3)))
        if best is not None:
            r, xr, xo = best[0], np.asarray(best[1]), np.asarray(best[2])
            self.risk_label.text = f"r = {r:.2f}"
            self.risk_label.position = tuple((xr + xo) / 2.0)
            self.risk_label.visible = True
        else:
            self.risk_label.visible = False

        if snap.target_m is not None:
            self.target.move(snap.target_m)
            self._trail_target.append(np.asarray(snap.target_m, dtype=float))
        if snap.tool_m is not None:
            self.tool.move(snap.tool_m)
            self._trail_tool.append(np.asarray(snap.tool_m, dtype=float))
        for trail, seg in ((self._trail_target, self.target_trail), (self._trail_tool, self.tool_trail)):
            if seg.visible and len(trail) >= 2:
                pts = np.asarray(trail)
                seg.update(pts[:-1], pts[1:])
        self.tick = snap.tick
        self.snapshot = snap
        return True
