"""The Tuning panel: every control is bound to engine parameters, and every change goes through
``engine.set_params`` (the one validated path the HTTP API uses too).

Direction of data, so nothing loops:

* browser -> engine: a control's callback (a viser thread) only queues the change on the
  :class:`CommandWorker`; the worker applies it (coalescing a slider drag to its latest value) and
  reports the result. A refusal (:class:`~app.errors.ParamError`) is shown, and the control is put
  back to the engine's value.
* engine -> browser: :meth:`TuningPanel.poll` (the UI thread, ~10 Hz) reads ``engine.params`` and
  writes a control only when the engine's value differs from what the control last showed and
  the user is not moving it right now. Writes made from Python reach the callbacks with
  ``client_id is None``: the callbacks ignore those, so a change made through the API never
  echoes back as a new change.
"""

from __future__ import annotations

import math
import queue
import threading
import time
from dataclasses import dataclass, field

from app.errors import ParamError, RiskspaceError
from app.runtime import params as P

TOUCH_HOLD_S = 0.6  # after the user moves a control, the poll leaves it alone this long


@dataclass
class Job:
    label: str
    fn: object  # callable() -> result
    keys: tuple = ()  # parameter names for a set_params job (coalesced by key set)
    binding: object = None
    client: object = None


class CommandWorker:
    """One thread that runs the UI's engine commands in order; consecutive parameter changes of
    the same controls collapse to the newest (a slider drag is one change per 0.1 s at most)."""

    def __init__(self, on_result):
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._on_result = on_result  # (job, ok: bool, message: str)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="ui-commands", daemon=True)
        self._thread.start()

    def submit(self, job: Job):
        self._q.put(job)

    def stop(self):
        self._stop.set()
        self._q.put(None)
        self._thread.join(2.0)

    def _run(self):
        while not self._stop.is_set():
            try:
                first = self._q.get(timeout=0.5)
            except queue.Empty:
                continue
            jobs = [first]
            while True:
                try:
                    jobs.append(self._q.get_nowait())
                except queue.Empty:
                    break
            for i, job in enumerate(jobs):
                if job is None:
                    return
                nxt = jobs[i + 1] if i + 1 < len(jobs) else None
                if job.keys and nxt is not None and nxt.keys == job.keys:
                    continue  # superseded by a newer value of the same controls
                try:
                    res = job.fn()
                except ParamError as exc:
                    self._on_result(job, False, str(exc))
                except RiskspaceError as exc:
                    self._on_result(job, False, str(exc))
                except Exception as exc:  # noqa: BLE001 - the worker must survive anything
                    self._on_result(job, False, f"{type(exc).__name__}: {exc}")
                else:
                    self._on_result(job, True, res if isinstance(res, str) else "")


@dataclass
class Binding:
    keys: tuple[str, ...]
    show: object  # callable(params) -> None: put the engine's values on the controls
    touched_s: float = 0.0
    shown: tuple | None = None
    handles: list = field(default_factory=list)


def _log10(x: float, lo: float, hi: float) -> float:
    return math.log10(min(max(float(x), lo), hi))


def _round_to(x: float, step: float) -> float:
    return round(round(x / step) * step, 10)


class TuningPanel:
    """Builds the controls in the current GUI container; ``poll(params)`` keeps them in sync."""

    def __init__(self, gui, engine, worker: CommandWorker, message_html, gate=None, refuse=None, armed=None):
        self.gui = gui
        self.armed = armed or (lambda: False)  # () -> bool: the drives are armed (task/controller then wait)
        self.engine = engine
        self.gate = gate  # .allowed(event): may this browser change things (token beyond loopback)
        self.refuse = refuse  # (client) -> None: say why not
        self.worker = worker
        self.message = message_html  # an add_html handle for "applied" / "refused" lines
        self.bindings: list[Binding] = []
        self.controls: dict[str, object] = {}  # name -> handle (tests find the page elements by id)
        p = dict(engine.params)
        S = P.SPECS

        with gui.add_folder("Risk space (2–11)"):
            self._log_slider("sigma_thre", "σ_thre (log₁₀)", p, marks=((-6, "1e-6"), (-4, "1e-4"), (-2, "0.01"), (0, "1")),
                             exact_label="σ_thre", step=0.05)
            self._slider("dbar_C_m", "d̄_C [m]", p, 0.02, 1.0, 0.01)
            self._slider("dbar_J_deg", "d̄_J [deg]", p, 0.5, 60.0, 0.5)
            self._slider("dbar_self_m", "d̄_self [m]", p, 0.005, 0.3, 0.005)
            self._dropdown("phi", "φ preset", p, S["phi"].choices)
            self._dropdown("psi", "ψ preset", p, S["psi"].choices)
            self._checkbox("obstacle_velocity", "person's velocity", p)
        with gui.add_folder("Risk impedance (16)"):
            self._log_slider("k_r", "k_r (log₁₀)", p, marks=((0, "1"), (2, "100"), (4, "1e4"), (6, "1e6")),
                             exact_label="k_r [1/s²]", step=0.05)
            self._log_slider("b_r", "b_r (log₁₀)", p, marks=((-1, "0.1"), (1, "10"), (2, "100"), (4, "1e4")),
                             exact_label="b_r [1/s]", step=0.05)
            self._bandwidth(p)
            self._slider("qd_thre_rad_s", "q̇_thre [rad/s]", p, 0.1, 100.0, 0.1)
        with gui.add_folder("Task gains"):
            self._slider("K_x", "K_x [1/s²]", p, 0.0, 100.0, 0.5)
            self._slider("B_x", "B_x [1/s]", p, 0.01, 50.0, 0.01)
            self._slider("K_q", "K_q [1/s²]", p, 0.0, 200.0, 0.5)
            self._slider("B_q", "B_q [1/s]", p, 0.01, 60.0, 0.01)
            self.task_zeta = gui.add_html(self._task_zeta_html(p))
        with gui.add_folder("Controller"):
            self._dropdown("controller", "controller", p, S["controller"].choices,
                           hint="vic: the paper's law (22) · tj: transpose Jacobian (34) · vl: velocity level (35) · "
                                "cbf: control-barrier QP safety filter (not in the paper)")
            self._dropdown("task", "task", p, S["task"].choices,
                           hint="triangle: Exp. 1 Cartesian impedance · hold: joint impedance at home")
            b = gui.add_button("defaults", hint="every parameter back to serve's defaults (controller and task kept): the paper's §4.3 values except k_r = 400, b_r = 40 and the serve task (README: Task tracking)")
            b.on_click(self._defaults)

    # ------------------------------------------------------------------ change path
    def change(self, changes: dict, binding: Binding | None = None, client=None, label: str | None = None, event=None):
        if event is not None and self.gate is not None and not self.gate.allowed(event):
            if binding is not None:  # put the control back at the next poll
                binding.touched_s = 0.0
                binding.shown = None
            if self.refuse is not None:
                self.refuse(client)
            return
        moving = [k for k in P.ARMED_REFUSED_PARAMS if k in changes and changes[k] != self.engine.params.get(k)]
        if moving and event is not None and self.armed():
            if binding is not None:
                binding.touched_s = 0.0
                binding.shown = None
            self.worker._on_result(Job(", ".join(moving), None, client=client), False, "the drives are armed — disarm first")
            return
        if binding is not None:
            binding.touched_s = time.monotonic()
        label = label or ", ".join(f"{k} = {_short(v)}" for k, v in changes.items())
        self.worker.submit(Job(label, lambda: self.engine.set_params(changes) and None, tuple(sorted(changes)), binding, client))

    def on_result(self, job: Job, ok: bool, msg: str):
        """Called by the worker thread."""
        if job.binding is not None and not ok:
            job.binding.touched_s = 0.0
            job.binding.shown = None  # put the control back to the engine's value at the next poll

    def poll(self, params: dict):
        now = time.monotonic()
        for b in self.bindings:
            vals = tuple(params.get(k) for k in b.keys)
            if vals == b.shown or now - b.touched_s < TOUCH_HOLD_S:
                continue
            b.shown = vals
            b.show(params)
        self.task_zeta.content = self._task_zeta_html(params)

    # ------------------------------------------------------------------ control builders
    def _bind(self, keys, show, handles) -> Binding:
        b = Binding(tuple(keys), show, handles=list(handles))
        b.shown = None
        self.bindings.append(b)
        return b

    def _user(self, event) -> bool:
        return event.client_id is not None  # writes from Python (the poll) have no client

    def _slider(self, key, label, p, lo, hi, step):
        spec = P.SPECS[key]
        lo, hi = max(lo, spec.lo), min(hi, spec.hi)
        v = float(p[key])
        h = self.gui.add_slider(label, min=lo, max=max(hi, v), step=step, initial_value=min(max(v, lo), max(hi, v)),
                                hint=f"{spec.help}. Default {spec.default:g} {spec.unit}".strip())
        self.controls[key] = h

        def show(params):
            x = float(params[key])
            if x > h.max:
                h.max = x
            if x < h.min:
                h.min = x
            h.value = x

        b = self._bind((key,), show, [h])

        @h.on_update
        def _(event):
            if self._user(event):
                self.change({key: float(h.value)}, b, event.client, event=event)

    def _log_slider(self, key, label, p, marks, exact_label, step):
        spec = P.SPECS[key]
        lo, hi = math.log10(spec.lo), math.log10(spec.hi)
        s = self.gui.add_slider(label, min=lo, max=hi, step=step, initial_value=_round_to(_log10(p[key], spec.lo, spec.hi), 1e-4),
                                marks=marks, hint=f"{spec.help}. Logarithmic: the slider moves log₁₀ of the value.")
        # no min/max: a typed out-of-range value reaches set_params and its refusal is shown;
        # the step sets the box's precision (viser rounds typed digits to it)
        n = self.gui.add_number(exact_label, initial_value=float(p[key]), step=min(spec.lo, 0.01),
                                hint=f"exact value; valid [{spec.lo:g}, {spec.hi:g}]; default {spec.default:g}")
        self.controls[key] = s
        self.controls[key + ":exact"] = n

        def show(params):
            x = float(params[key])
            s.value = _round_to(_log10(x, spec.lo, spec.hi), 1e-4)
            n.value = x

        b = self._bind((key,), show, [s, n])

        @s.on_update
        def _(event):
            if self._user(event):
                self.change({key: float(f"{10.0 ** s.value:.4g}")}, b, event.client, event=event)

        @n.on_update
        def _(event):
            if self._user(event):
                self.change({key: float(n.value)}, b, event.client, event=event)

    def _dropdown(self, key, label, p, options, hint=None):
        h = self.gui.add_dropdown(label, tuple(options), initial_value=p[key], hint=hint or P.SPECS[key].help)
        self.controls[key] = h

        def show(params):
            h.value = params[key]

        b = self._bind((key,), show, [h])

        @h.on_update
        def _(event):
            if self._user(event):
                self.change({key: h.value}, b, event.client, event=event)

    def _checkbox(self, key, label, p):
        h = self.gui.add_checkbox(label, bool(p[key]), hint=P.SPECS[key].help)
        self.controls[key] = h

        def show(params):
            h.value = bool(params[key])

        b = self._bind((key,), show, [h])

        @h.on_update
        def _(event):
            if self._user(event):
                self.change({key: bool(h.value)}, b, event.client, event=event)

    def _bandwidth(self, p):
        """k_r = ω², b_r = 2ζω: the same two parameters as a natural frequency and a damping ratio."""
        w = self.gui.add_number("ω_n [rad/s]", initial_value=round(math.sqrt(p["k_r"]), 4), min=1.0, max=1000.0, step=0.1,
                                hint="natural frequency of the risk dynamics, √k_r; bandwidth f = ω_n / 2π")
        z = self.gui.add_number("ζ (damping)", initial_value=round(p["b_r"] / (2 * math.sqrt(p["k_r"])), 4), min=0.01, max=100.0,
                                step=0.01, hint="damping ratio b_r / (2 √k_r); 1 = critically damped (the paper)")
        info = self.gui.add_html(_bw_html(p))
        crit = self.gui.add_button("critically damp (ζ = 1)", hint="b_r = 2 √k_r")
        self.controls["omega_n"] = w
        self.controls["zeta"] = z

        def show(params):
            w.value = round(math.sqrt(params["k_r"]), 4)
            z.value = round(params["b_r"] / (2 * math.sqrt(params["k_r"])), 4)
            info.content = _bw_html(params)

        b = self._bind(("k_r", "b_r"), show, [w, z])

        def push(event):
            if self._user(event):
                om, ze = float(w.value), float(z.value)
                self.change({"k_r": round(om * om, 6), "b_r": round(2 * ze * om, 6)}, b, event.client, event=event)

        w.on_update(push)
        z.on_update(push)

        @crit.on_click
        def _(event):
            kr = float(self.engine.params["k_r"])
            self.change({"b_r": round(2 * math.sqrt(kr), 6)}, None, event.client, label="critical damping", event=event)

    def _defaults(self, event):
        d = P.defaults()
        keep = ("controller", "task")
        self.change({k: v for k, v in d.items() if k not in keep}, None, event.client, label="defaults", event=event)

    @staticmethod
    def _task_zeta_html(p):
        try:
            zx = p["B_x"] / (2 * math.sqrt(p["K_x"])) if p["K_x"] > 0 else float("inf")
            zq = p["B_q"] / (2 * math.sqrt(p["K_q"])) if p["K_q"] > 0 else float("inf")
        except (KeyError, TypeError):
            return ""
        return (f"<div style='font-size:.8em;color:#868e96;padding:0 10px 6px'>damping ratios: "
                f"Cartesian ζ = {zx:.2f}, joint ζ = {zq:.2f} (1 = critical)</div>")


def _bw_html(p) -> str:
    try:
        w = math.sqrt(p["k_r"])
        return (f"<div style='font-size:.8em;color:#868e96;padding:0 10px 6px'>k_r = {p['k_r']:g}, b_r = {p['b_r']:g} → "
                f"ω_n = {w:.3g} rad/s (f = {w / (2 * math.pi):.3g} Hz), ζ = {p['b_r'] / (2 * w):.3g}. "
                f"Paper: k_r 100, b_r 20 (ω_n 10 rad/s, ζ 1)</div>")
    except (KeyError, TypeError, ValueError, ZeroDivisionError):
        return ""


def _short(v) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)
