"""``riskspace sweep RUN.mcap... --grid NAME=v1,v2 [--grid ...] --out DIR`` (registered by app.cli)."""

from __future__ import annotations

import sys


def add_sweep_parser(sub) -> None:
    sw = sub.add_parser("sweep", help="what-if replays of recordings over a parameter grid, on Dask (DIR/sweep.csv + figures)",
                        description="Replay every recording at every grid point (deterministic what-if replays, "
                                    "as riskspace replay --set) on a Dask cluster: a LocalCluster by default, "
                                    "an existing scheduler with --scheduler.")
    sw.add_argument("runs", nargs="+", metavar="RUN.mcap", help="recordings made by riskspace record (or the UI/API)")
    sw.add_argument("--grid", action="append", metavar="NAME=v1,v2,...",
                    help="a parameter axis (any name of GET /api/params), repeatable; the grid is their product")
    sw.add_argument("--controllers", metavar="LIST", help="comma-separated controllers as one more axis, e.g. vic,tj,vl")
    sw.add_argument("--scheduler", metavar="ADDRESS", help="an existing Dask scheduler, e.g. tcp://10.0.0.5:8786 (default: a LocalCluster)")
    sw.add_argument("--workers", type=int, metavar="N",
                    help="LocalCluster: N single-threaded worker processes (default: one per CPU); 0: serially, no Dask")
    sw.add_argument("--ship", choices=("auto", "path", "bytes"), default="auto",
                    help="send each recording to the workers by path or by bytes; auto (default): by path on a LocalCluster, "
                         "and on --scheduler by path only if every worker sees the same file (size + SHA-256) at that path")
    sw.add_argument("--out", required=True, metavar="DIR", help="output folder (created if missing)")
    sw.add_argument("--quiet", action="store_true", help="no progress bar")
    sw.set_defaults(fn=cmd_sweep)


def cmd_sweep(args) -> int:
    from app.errors import RiskspaceError
    from app.sweep.grid import grid_points, parse_grid
    from app.sweep.outputs import write_outputs
    from app.sweep.run import run_sweep

    if args.workers is not None and args.workers < 0:
        raise RiskspaceError(f"--workers must be >= 0, got {args.workers}")
    axes = parse_grid(args.grid or [], args.controllers)
    points = grid_points(axes)
    res = run_sweep(args.runs, points, scheduler=args.scheduler, workers=args.workers, ship=args.ship, progress=not args.quiet)
    paths = write_outputs(res, args.out)
    n = len(res.rows)
    per = f"{res.seconds_per_replay:.2f} s per replay" if res.seconds_per_replay is not None else "no replay finished"
    print(f"{n} replays ({len(args.runs)} recordings x {len(points)} grid points) in {res.wall_s:.1f} s, {per}")
    print("shipped: " + ", ".join(f"{p} by {how}" for p, how in res.shipped.items()))
    print(f"wrote {', '.join(str(v) for k, v in paths.items() if k != 'heatmaps')}"
          + (f" and {len(paths['heatmaps'])} heatmap(s)" if paths["heatmaps"] else ""))
    for r in res.failed:
        print(f"riskspace sweep: FAILED {r['error']}", file=sys.stderr)
    return 1 if res.failed else 0
