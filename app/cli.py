"""The ``riskspace`` command line (same as ``python -m app``).

One function per command (``_cmd_NAME(args) -> exit code``), all run by
:func:`app.cli_args.run_command`: a user's mistake (a missing or wrong file, a busy port, a bad
value) is one line on stderr, ``riskspace CMD: what is wrong``, and exit code 2; never a
traceback (``RISKSPACE_DEBUG=1`` shows it). Usage errors are one line too
(:class:`app.usage.OneLineParser`).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from app.cli_args import check_file_source, check_out_dir, check_out_file, host_entry, run_command
from app.errors import RiskspaceError
from app.usage import OneLineParser, port_number, positive_float, positive_int


def _warm_kernels() -> None:
    """First run: compile the kernels with a notice and progress (silent once cached)."""
    from app.runtime.first_start import ensure_kernels

    ensure_kernels()


def _cmd_reproduce(args) -> int:
    from app.sim.paper import SIMS, reproduce

    if args.which not in (*SIMS, "all"):
        print(f"riskspace reproduce: unknown simulation {args.which!r}; choose one of {', '.join((*SIMS, 'all'))}", file=sys.stderr)
        return 2
    check_out_dir(args.out, "--out")
    _warm_kernels()
    results = reproduce(args.which, Path(args.out))
    for name, m in results.items():
        claims = m.get("claims", {})
        held = sum(1 for c in claims.values() if c["holds"])
        print(f"{name}: {held}/{len(claims)} of the paper's claims reproduced -> {Path(args.out) / (name + '.json')}")
        for text, c in claims.items():
            print(f"   [{'x' if c['holds'] else ' '}] {text}")
    return 0


def _cmd_bench(args) -> int:
    _warm_kernels()
    if args.loop or args.find_max_rate:
        return _cmd_bench_loop(args)
    from app.bench import format_report, run_bench

    results = [run_bench("numba", ticks=args.ticks), run_bench("numba", ticks=args.ticks, bounded=False),
               run_bench("numba", ticks=max(200, args.ticks // 10), controller="cbf")]  # the "cbf tick" line
    if not args.fast_only:
        results.append(run_bench("numpy", ticks=max(200, args.ticks // 20)))
        results.append(run_bench("coal", ticks=max(100, args.ticks // 100)))
    if args.json:
        print(json.dumps(results, indent=2))
    else:
        print(format_report(results))
    return 0


def _cmd_bench_loop(args) -> int:
    """The live loop as serve runs it (app.bench_loop): 3 clients on /api/state, --ui a browser too."""
    from app.bench_loop import find_max_rate, format_loop_report, format_max_rate, run_loop_bench

    import contextlib

    log = (lambda msg: print(msg, file=sys.stderr)) if not args.json else None
    with contextlib.redirect_stdout(sys.stderr):  # stdout is the result only (viser prints a banner)
        if args.find_max_rate:
            res = find_max_rate(args.seconds, ui=args.ui, kernel_ticks=args.ticks, log=log)
        else:
            res = run_loop_bench(args.seconds, args.rate, ui=args.ui, kernel_ticks=args.ticks, log=log)
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print(format_max_rate(res) if args.find_max_rate else format_loop_report(res))
    return 0


def _engine_from_args(args, realtime: bool, process: bool = False):
    from app.runtime import params as P
    from app.runtime.engine import Engine, EngineConfig
    from app.skeleton.calibration import load_extrinsics

    source = args.source
    scenario = source[4:] if source.startswith("sim:") else None
    changes = P.parse_assignments(getattr(args, "set", None) or [])
    for name in ("task", "controller"):
        if getattr(args, name, None):
            changes[name] = getattr(args, name)
    camera = None
    if getattr(args, "camera", None):
        camera = tuple(map(tuple, load_extrinsics(Path(args.camera)).tolist()))
    limits = None
    if getattr(args, "drives", None):  # the drives file's limits where they are tighter than the DH file's
        from app.drives.config import DrivesConfig

        limits = tuple(tuple(map(float, a)) for a in DrivesConfig.load(Path(args.drives)).joint_limits(missing="nan"))
    cfg = EngineConfig(rate_hz=args.rate, realtime=realtime, seed=args.seed, scenario=scenario, source=source,
                       T_robot_camera=camera, stale_after_s=args.stale_after, noise_m=args.noise, latency_s=args.latency,
                       joint_limits=limits)
    _warm_kernels()  # every input checked above: now the first run's compile (its notice and progress)
    if process:  # the live loop gets its own interpreter (see app.runtime.process)
        from app.runtime.process import EngineProcess

        return EngineProcess(cfg, changes)
    return Engine(cfg, changes)


def _attach_source(engine, spec: str):
    from app.inputs import make_source

    kw = {"group_s": 0.008} if spec.startswith("osc:") else {}  # one frame per sensor burst: several people at once
    src = make_source(spec, lambda frame, received_s: engine.push_frame(frame, spec), engine.rejects, **kw)
    if src is not None:
        src.start()
    return src


def _check_serve_ports(args) -> None:
    """Before anything starts: the API and UI ports must be free (0: any free one)."""
    from app.ports import PortInUse, check_free

    if not args.no_ui and args.ui_port == args.api_port != 0:
        raise PortInUse(f"--ui-port and --api-port are both {args.ui_port}")
    check_free(args.host, args.api_port, "API", "--api-port")
    if not args.no_ui:
        check_free(args.host, args.ui_port, "UI", "--ui-port")


def _cmd_serve(args) -> int:
    import contextlib
    import secrets
    import signal
    import threading

    from app.api.server import ApiServer, create_app, is_loopback

    _check_serve_ports(args)
    check_file_source(args.source)
    check_out_dir(args.recordings, "--recordings")
    sys.setswitchinterval(2e-4)  # the drive streamer's thread gets the GIL back within 0.2 ms
    beyond = not is_loopback(args.host)
    token = os.environ.get("RISKSPACE_TOKEN") or secrets.token_urlsafe(18)  # arming always needs it
    allow = {"allow_origins": tuple(args.allow_origin or ()), "allow_hosts": tuple(args.allow_host or ())}
    with contextlib.ExitStack() as running:  # stopped in reverse order, also when starting fails
        ui = None
        if not args.no_ui:  # up first: the page says "starting…" while the kernels compile
            from app.ui.app import UiServer

            ui = UiServer.starting(host=args.host, port=args.ui_port, token=token, lock_changes=beyond, **allow)
            running.callback(ui.stop)
            print(f"UI {ui.url} (starting)", flush=True)
        engine = _engine_from_args(args, realtime=True, process=True)
        running.callback(engine.stop)
        if beyond:
            print(f"bound to {args.host} beyond loopback: every change (API and UI) and arming the drives need the token")
        else:
            print("arming the drives needs the token (the UI offers it to a browser on this computer)")
        print(f"  RISKSPACE_TOKEN={token}")
        drives = None
        if args.drives:
            from app.drives.streamer import DriveStreamer

            drives = DriveStreamer.from_file(Path(args.drives), engine)
            running.callback(drives.shutdown, "process exiting")
        src = _attach_source(engine, args.source)
        if src is not None:
            running.callback(src.stop)
        api = ApiServer(create_app(engine, Path(args.recordings), token if beyond else None, drives, arm_token=token,
                                   host=args.host, **allow), args.host, args.api_port).start()
        running.callback(api.stop)
        print(f"riskspace {args.source}: API {api.url}/api/state  (OpenAPI {api.url}/docs)", flush=True)
        if ui is not None:
            ui.attach(engine, drives=drives, api_url=api.url)
            print(f"UI {ui.url}", flush=True)
        if args.foxglove_port is not None:  # app.foxglove.live: read-only, same Origin/Host rules
            from app.foxglove.live import FoxgloveLive

            fox = FoxgloveLive(engine, args.foxglove_port, host=args.host, **allow).start()
            running.callback(fox.stop)
            print(f"Foxglove {fox.url} (Open connection > Foxglove WebSocket)", flush=True)
        if drives is not None:  # on exit the drives stop first, as ever (shutdown is idempotent)
            running.callback(drives.shutdown, "process exiting")
        stop = threading.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
        while not stop.wait(0.5):
            pass
    return 0


def _cmd_record(args) -> int:
    """Headless by default: a simulated person or a file's frames are applied at the ticks of their
    time stamps and the loop runs as fast as the CPU allows, so the same command gives the same
    recording and report on any machine (``--realtime``: wall-clock pacing). Live sockets (udp,
    osc) are real time by nature."""
    import time

    out = Path(args.out)
    if out.suffix != ".mcap":
        out = out.with_suffix(".mcap")
    check_out_file(out, "--out")
    check_out_file(args.report, "--report")
    check_file_source(args.source)
    live = args.source.startswith(("udp:", "osc:"))
    realtime = live or args.realtime
    engine = _engine_from_args(args, realtime=realtime)
    src = None
    if realtime and not args.source.startswith("sim:"):
        src = _attach_source(engine, args.source)
    elif args.source.startswith("file:"):
        from app.runtime.schedule import FrameSchedule

        engine.set_schedule(FrameSchedule.from_ndjson(args.source[5:], engine.dt_s, engine.k, engine.rejects))
    n = int(round(args.duration * args.rate))
    engine.start_recording(out)
    if not realtime:
        from tqdm import tqdm

        with tqdm(total=n, unit="tick", unit_scale=True, desc="record", mininterval=0.5, disable=args.quiet) as bar:
            engine.run_ticks(n, bar)
    else:
        engine.start()
        time.sleep(args.duration)
    rec = engine.stop_recording()
    engine.stop()
    if src is not None:
        src.stop()
    report = engine.report()
    _write_report(report, args.report)
    print(f"recorded {out} ({rec['messages']} messages){'; ERROR: ' + rec['error'] if rec.get('error') else ''}")
    return 0 if not rec.get("error") else 1


def _cmd_replay(args) -> int:
    """Bit for bit by default; with --set the what-if: both runs side by side (--report: both)."""
    from app.runtime import params as P
    from app.runtime.replay import format_what_if, replay, what_if

    from app.runtime.recording import read_recording

    overrides = P.parse_assignments(args.set or [])
    run = Path(args.run)
    if not run.is_file():
        raise RiskspaceError(f"{run}: no such recording (expected RUN.mcap from riskspace record or the UI)")
    check_out_file(args.report, "--report")
    rec = read_recording(run)  # a wrong file is refused before anything compiles
    if args.ui:
        from app.ports import check_free

        check_free("127.0.0.1", args.ui_port, "UI", "--ui-port")
        _warm_kernels()
        from app.ui.replay import replay_ui

        return replay_ui(run, overrides, port=args.ui_port)
    _warm_kernels()
    if overrides:
        w = what_if(run, overrides, progress=not args.quiet, rec=rec)
        print(format_what_if(w))
        if args.report:
            Path(args.report).write_text(json.dumps(w.to_json(), indent=2) + "\n")
        verdict = "identical bit for bit" if w.original.identical else f"DIFFERS by up to {w.original.max_state_diff_rad:.3g} rad"
        print(f"what-if {overrides} against the recorded parameters (* = changed; the original replay is {verdict})"
              f"{'; both written to ' + args.report if args.report else ''}")
        return 0
    res = replay(run, overrides, progress=not args.quiet, rec=rec)
    _write_report(res.report, args.report)
    verdict = "identical bit for bit" if res.identical else f"DIFFERS by up to {res.max_state_diff_rad:.3g} rad"
    print(f"replayed {res.states_compared} recorded state samples: {verdict}{' (recording was cut short)' if res.truncated else ''}")
    return 0 if res.identical else 1


def _cmd_evaluate(args) -> int:
    """Every motion x controller headless on the tick clock: DIR/summary.json|md + clearance.png."""
    import time

    from app.evaluate import evaluate, parse_controllers, select_motions, write_outputs
    from app.runtime import params as P

    if args.export_motions:
        from app.sim.motions import export_motions

        check_out_dir(args.export_motions, "--export-motions")
        paths = export_motions(args.export_motions, select_motions(args.motions, args.only))
        print(f"wrote {len(paths)} motions to {args.export_motions} (edit them, then --motions {args.export_motions})")
        if not args.out:
            return 0
    if not args.out:
        print("riskspace evaluate: --out DIR is required (or --export-motions DIR alone)", file=sys.stderr)
        return 2
    check_out_dir(args.out, "--out")
    overrides = P.parse_assignments(args.set or [])
    motions = select_motions(args.motions, args.only, args.duration)
    _warm_kernels()
    t0 = time.perf_counter()
    camera = None
    if args.camera:
        from app.skeleton.calibration import load_extrinsics

        camera = load_extrinsics(Path(args.camera))
    result = evaluate(motions, parse_controllers(args.controllers), args.task, overrides, jobs=args.jobs,
                      rate_hz=args.rate, progress=not args.quiet, T_robot_camera=camera)
    paths = write_outputs(result, args.out)
    print(paths["md"].read_text())
    print(f"wrote {paths['json']}, {paths['md']}, {paths['png']} ({time.perf_counter() - t0:.1f} s)")
    return 0


def _write_report(report: dict, path):
    text = json.dumps(report, indent=2)
    print(text)
    if path:
        Path(path).write_text(text + "\n")


def _add_engine_args(p, default_source="sim:exp2"):
    from app.runtime.params import CONTROLLERS

    p.add_argument("--source", default=default_source,
                   help="skeleton source: sim:NAME (simulated person, see GET /api/scenarios), file:PATH.ndjson, "
                        "udp:HOST:PORT (skel/1 datagrams) or osc:HOST:PORT (KinectV2-OSC); default %(default)s")
    p.add_argument("--task", choices=("triangle", "hold"), help="original controller: Exp. 1 triangle or hold the home pose")
    p.add_argument("--controller", choices=CONTROLLERS,
                   help="vic (the paper), tj (34), vl (35) or cbf (a control-barrier QP safety filter, not in the paper)")
    p.add_argument("--set", action="append", metavar="NAME=VALUE", help="any parameter of GET /api/params, repeatable")
    p.add_argument("--rate", type=positive_float, default=1000.0, help="control loop rate [Hz] (default %(default)s; the paper: 20000)")
    p.add_argument("--seed", type=int, default=0, help="seed of the simulated person's sensor noise")
    p.add_argument("--noise", type=float, default=0.0, metavar="M", help="sim: Gaussian sensor noise per joint [m] (Kinect: ~0.01)")
    p.add_argument("--latency", type=float, default=0.0, metavar="S", help="sim: sensor latency [s] (Kinect: ~0.05-0.1)")
    p.add_argument("--camera", help="TOML with the camera->robot 4x4 (riskspace calibrate writes it)")
    p.add_argument("--stale-after", type=positive_float, default=0.2, help="seconds without a frame before the arm stops (default %(default)s)")


def build_parser() -> argparse.ArgumentParser:
    ap = OneLineParser(
        prog="riskspace",
        description="Risk-space virtual impedance control for safe human-robot interaction (Lo, Cheng, Huang).",
    )
    sub = ap.add_subparsers(dest="cmd", required=True, metavar="{serve,record,replay,calibrate,drives-emulator,reproduce,bench,evaluate,sweep}")
    sp = sub.add_parser("serve", help="run the engine with the web UI (:8080) and the HTTP API (:8000)")
    _add_engine_args(sp)
    sp.add_argument("--drives", help="drives TOML: stream to FAULHABER MCDC drives once armed (UI toggle or POST /api/drives)")
    sp.add_argument("--no-ui", action="store_true", help="API only")
    sp.add_argument("--host", default="127.0.0.1", help="bind address (default %(default)s; beyond loopback every change needs the token, arming always does)")
    sp.add_argument("--ui-port", type=port_number, default=8080, help="UI port (default %(default)s; 0: a free one, printed; a busy port is an error)")
    sp.add_argument("--api-port", type=port_number, default=8000, help="API port (default %(default)s; 0: a free one, printed; a busy port is an error)")
    sp.add_argument("--recordings", default="recordings", help="folder of recordings made from the UI/API (default %(default)s)")
    sp.add_argument("--allow-origin", action="append", metavar="URL",
                    help="a browser Origin allowed besides the server's own (e.g. https://ops.example behind a proxy); repeatable")
    sp.add_argument("--allow-host", action="append", metavar="NAME[:PORT]", type=host_entry,
                    help="a Host header allowed besides localhost, 127.0.0.1, [::1] and the bound address; repeatable")
    sp.add_argument("--foxglove-port", type=int, metavar="P",
                    help="also serve /tf, /scene, /joint_states, /risk live over the Foxglove WebSocket protocol on P (read-only)")
    sp.set_defaults(fn=_cmd_serve)

    rc = sub.add_parser("record", help="run headless and record everything needed to re-run the session (MCAP)")
    _add_engine_args(rc)
    rc.add_argument("--duration", type=positive_float, required=True, help="seconds of robot time to record")
    rc.add_argument("--out", required=True, help="the recording, RUN.mcap")
    rc.add_argument("--report", help="also write the report JSON here")
    rc.add_argument("--quiet", action="store_true", help="no progress bar")
    rc.add_argument("--realtime", action="store_true",
                    help="pace the run by the wall clock (default: ticks are the clock and the run goes as fast as the CPU allows)")
    rc.set_defaults(fn=_cmd_record)

    rr = sub.add_parser("replay", help="re-run the controller on a recording (bit for bit), or answer what-if with --set (both side by side)")
    rr.add_argument("run", help="RUN.mcap")
    rr.add_argument("--set", action="append", metavar="NAME=VALUE",
                    help="override a parameter for the whole replay: prints the original and the what-if report side by side")
    rr.add_argument("--report", help="also write the report JSON here (with --set: {original, what_if, difference})")
    rr.add_argument("--ui", action="store_true", help="show the replay in the browser with a timeline")
    rr.add_argument("--ui-port", type=port_number, default=8080, help="UI port for --ui (default %(default)s; 0: a free one, printed)")
    rr.add_argument("--quiet", action="store_true", help="no progress bar")
    rr.set_defaults(fn=_cmd_replay)

    sub.add_parser("calibrate", help="camera->robot extrinsics from >= 3 point pairs (OpenCV); riskspace calibrate --help", add_help=False)
    sub.add_parser("drives-emulator", help="emulated FAULHABER MCDC drives on pseudo-terminals + a matching drives file; riskspace drives-emulator --help", add_help=False)

    rp = sub.add_parser("reproduce", help="re-run the paper's §4.2 simulations (PNG figures + DIR/<sim>.json metrics)")
    rp.add_argument("which", help="sim1 (Fig. 5), sim2 (Fig. 6), sim3 (Fig. 7) or all")
    rp.add_argument("--out", required=True, help="output directory (created if missing)")
    rp.set_defaults(fn=_cmd_reproduce)
    bp = sub.add_parser("bench", help="controller tick timing on the standard scene (median, p99, ticks/s)")
    bp.add_argument("--json", action="store_true", help="print the results as JSON")
    bp.add_argument("--ticks", type=positive_int, default=20000, help="ticks timed on the fast path (default 20000)")
    bp.add_argument("--fast-only", action="store_true", help="skip the numpy and coal reference paths")
    bp.add_argument("--loop", action="store_true",
                    help="time the live loop as serve runs it (own process, API up, 3 clients polling /api/state at 30 Hz)")
    bp.add_argument("--seconds", type=positive_float, default=20.0, help="--loop: seconds measured (default %(default)s)")
    bp.add_argument("--rate", type=positive_float, default=1000.0, help="--loop: control loop rate [Hz] (default %(default)s)")
    bp.add_argument("--ui", action="store_true", help="--loop: also the viser UI with a headless Chromium on the page")
    bp.add_argument("--find-max-rate", action="store_true",
                    help="--loop at 1k, 2k, 5k, 10k, 20k Hz (--seconds each): the highest rate with overruns <= 1 %%")
    bp.set_defaults(fn=_cmd_bench)
    ev = sub.add_parser("evaluate", help="safety battery: every human motion x controller headless (DIR/summary.json|md, clearance.png)")
    ev.add_argument("--motions", metavar="DIR", help="folder of NAME.ndjson skel/1 motions (default: the built-in library)")
    ev.add_argument("--controllers", metavar="LIST", help="comma-separated, e.g. vic,tj,vl,cbf (default: every controller)")
    ev.add_argument("--task", choices=("triangle", "hold"), default="triangle", help="original controller (default %(default)s)")
    ev.add_argument("--set", action="append", metavar="NAME=VALUE", help="any parameter of GET /api/params, repeatable")
    ev.add_argument("--jobs", type=positive_int, default=1, help="motions run in N parallel processes (same results; default 1)")
    ev.add_argument("--rate", type=positive_float, default=1000.0, help="control loop rate [Hz] (default %(default)s)")
    ev.add_argument("--only", metavar="NAMES", help="comma-separated motion names (default: all)")
    ev.add_argument("--duration", type=positive_float, metavar="S", help="cut every motion to its first S seconds")
    ev.add_argument("--export-motions", metavar="DIR", help="write the motions as NDJSON files into DIR (then exit unless --out)")
    ev.add_argument("--out", metavar="DIR", help="output folder (created if missing)")
    ev.add_argument("--camera", help="TOML with the camera->robot 4x4, for motions recorded in the camera frame")
    ev.add_argument("--quiet", action="store_true", help="no progress bar")
    ev.set_defaults(fn=_cmd_evaluate)
    from app.sweep.cli import add_sweep_parser  # riskspace sweep (app.sweep)

    add_sweep_parser(sub)
    return ap


def _cmd_calibrate(argv: list[str]) -> int:
    from app.skeleton.calibration import calibrate_main

    return calibrate_main(argv)


def _cmd_drives_emulator(argv: list[str]) -> int:
    from app.drives.emulator import emulator_main

    return emulator_main(argv)


OWN_PARSERS = {"calibrate": _cmd_calibrate, "drives-emulator": _cmd_drives_emulator}  # argparse REMAINDER drops leading options


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] and argv[0] in OWN_PARSERS:
        return run_command(argv[0], OWN_PARSERS[argv[0]], argv[1:])
    args = build_parser().parse_args(argv)
    return run_command(args.cmd, args.fn, args)


if __name__ == "__main__":  # python -m app.cli (python -m app works too)
    raise SystemExit(main())
