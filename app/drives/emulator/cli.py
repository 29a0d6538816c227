"""``riskspace drives-emulator``: emulated MCDC 3006 S drives for the arm's joints on
pseudo-terminals until Ctrl-C, and a matching drives file (``riskspace serve --drives FILE``)."""

from __future__ import annotations

import signal
import threading

from app.drives.emulator.rig import DriveEmulator
from app.drives.protocol.framing import BAUD_RATES
from app.robot.dh import load_dh
from app.usage import OneLineParser


def emulator_main(argv=None) -> int:
    """``riskspace drives-emulator``: emulated drives on pseudo-terminals until Ctrl-C."""
    ap = OneLineParser(prog="riskspace drives-emulator",  # a usage error is one line (app.usage)
                                 description="Emulate FAULHABER MCDC 3006 S drives for the arm's joints on pseudo-terminals "
                                             "and write a matching drives file (riskspace serve --drives FILE).")
    ap.add_argument("--out", default="drives.toml", help="drives file to write (default drives.toml)")
    ap.add_argument("--drives-per-port", type=int, default=1, help="drives sharing one line (node numbers 1..n); default 1")
    ap.add_argument("--baud", type=int, default=115200, choices=BAUD_RATES, help="line speed (default 115200)")
    ap.add_argument("--encres", type=int, default=2048, help="encoder counts per motor revolution (default 2048)")
    ap.add_argument("--gear-ratio", type=float, default=66.0, help="gearbox ratio (default 66)")
    ap.add_argument("--answer-mode", type=int, default=2, choices=(1, 2), help="[stream] answer_mode written to the file (default 2)")
    ap.add_argument("--q0", type=float, nargs="*", help="initial joint angles [rad] (default all 0)")
    ap.add_argument("--no-char-delay", action="store_true", help="answer instantly instead of at the line speed")
    args = ap.parse_args(argv)
    if args.drives_per_port < 1:
        ap.error("--drives-per-port must be >= 1")
    n_joints = len(load_dh().joints)
    if args.q0 and len(args.q0) != n_joints:
        ap.error(f"--q0 takes one angle per joint ({n_joints}), got {len(args.q0)}")
    emu = DriveEmulator.for_joints(drives_per_port=args.drives_per_port, baud=args.baud, encres=args.encres,
                                   gear_ratio=args.gear_ratio, q0_rad=args.q0 or None, char_delay=not args.no_char_delay)
    stop = threading.Event()
    in_main = threading.current_thread() is threading.main_thread()
    if in_main:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    emu.start()
    try:
        out = emu.write_config(args.out, stream={"answer_mode": args.answer_mode})
        print(f"emulated MCDC 3006 S drives ({args.baud} baud, {args.drives_per_port} per port, ENCRES {args.encres}, gear {args.gear_ratio:g}):")
        for m in emu.joints.values():
            node = f"node {m.node}" if m.node is not None else "no node"
            print(f"  {m.joint:<15} {emu.ports[m.port].path:<14} {node}")
        print(f"wrote {out}: riskspace serve --drives {out}")
        print("Ctrl-C to stop", flush=True)
        while not stop.is_set():
            # sleep without waking: a main thread that woke up periodically would take the GIL at
            # normal priority and could be preempted holding it, stalling the real-time I/O thread
            if in_main and hasattr(signal, "pause"):
                signal.pause()
            else:
                stop.wait(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        emu.close()
    return 0
