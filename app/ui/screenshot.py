"""Take the README's screenshot of the live UI: ``python -m app.ui.screenshot docs/ui.png``.

Starts the engine in its own process, as ``riskspace serve`` does (simulated person ``exp2``
reaching for the arm), and the UI, opens it
in headless Chromium (Debian's ``/usr/bin/chromium`` through Playwright; no browser download),
and keeps the first capture that shows the arm avoiding: a region other than FREE in the badge
and the light-blue risk directions in the 3D view. Needs the ``[dev]`` extra (playwright).
"""

from __future__ import annotations

import argparse
import io
import sys
import time
from pathlib import Path

import numpy as np

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
        "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run"]


def risk_line_pixels(png: bytes, box=(420, 60, 1180, 960)) -> int:
    """How many pixels of the 3D view have the risk directions' light blue."""
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=int)
    x0, y0, x1, y1 = box
    v = img[y0:y1, x0:x1]
    r, g, b = v[..., 0], v[..., 1], v[..., 2]
    return int(((b > 190) & (g > 170) & (b - r > 45)).sum())


def badge_region(png: bytes, w: int) -> str | None:
    """Which region the captured badge shows, from its colour (top of the right-hand panel)."""
    from PIL import Image

    from app.ui.status import REGION_COLOURS

    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=int)
    x0 = int(w - 380)
    patch = img[70:110, x0 : x0 + 40].reshape(-1, 3)
    best, dist = None, 1e9
    for region, (bg, _fg) in REGION_COLOURS.items():
        c = np.array([int(bg[i : i + 2], 16) for i in (1, 3, 5)])
        d = float(np.min(np.abs(patch - c).sum(axis=1)))
        if d < dist:
            best, dist = region, d
    return best if dist < 40 else None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m app.ui.screenshot", description=__doc__.splitlines()[0])
    ap.add_argument("out", nargs="?", default="docs/ui.png")
    ap.add_argument("--scenario", default="exp2")
    ap.add_argument("--tries", type=int, default=12, help="captures at most")
    ap.add_argument("--size", default="1600x1000")
    args = ap.parse_args(argv)
    from playwright.sync_api import sync_playwright

    from app.runtime.engine import EngineConfig
    from app.runtime.process import EngineProcess
    from app.ui.app import UiServer

    w, h = (int(v) for v in args.size.split("x"))
    eng = EngineProcess(EngineConfig(rate_hz=1000, realtime=True, scenario=args.scenario, source=f"sim:{args.scenario}"))
    ui = UiServer(eng, port=0)
    ui.server.initial_camera.position = (1.0, -1.5, 1.35)  # a little closer than the default view
    ui.server.initial_camera.look_at = (0.6, 0.0, 0.9)
    best = (-1, None)
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
            page = browser.new_page(viewport={"width": w, "height": h})
            page.goto(f"http://127.0.0.1:{ui.port}")
            page.get_by_text("closest person").wait_for(timeout=30_000)
            time.sleep(5.0)  # meshes, fade-in
            for btn in page.locator(".mantine-Notification-closeButton").all():  # the software-WebGL notice
                btn.click(force=True)
            deadline = time.monotonic() + 120.0
            tries = 0
            while tries < args.tries and time.monotonic() < deadline:
                snap = eng.snapshot()
                if snap is None or snap.region == "S_o" or len(snap.active or ()) < 2:
                    time.sleep(0.05)
                    continue
                tries += 1
                png = page.screenshot()
                n = risk_line_pixels(png, (int(w * 0.27), 60, int(w * 0.74), h - 40))
                region = badge_region(png, w)
                avoiding = region in ("S_Bo", "S_Bp")  # what the picture shows, not the snapshot
                score = n + (10_000 if avoiding else 0)
                print(f"capture: badge {region}, {n} risk-line pixels")
                if score > best[0]:
                    best = (score, png)
                if avoiding and n > 300:
                    break
            browser.close()
    finally:
        ui.stop()
        eng.stop()
    if best[1] is None:
        print("no capture with the arm avoiding", file=sys.stderr)
        return 1
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(best[1])
    print(f"wrote {out} (score {best[0]})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
