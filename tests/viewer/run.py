"""The live view in a real browser: Foxglove Studio 1.48 (npm's @foxglove/studio-base web bundle) in Debian's
chromium, driven by Playwright, with docs/foxglove-layout.json unmodified.

    python tests/viewer/run.py            # starts `facefind up`, checks its live view, then its recording
    python tests/viewer/run.py --live ws://127.0.0.1:8765          # an already running live view only
    python tests/viewer/run.py --recording runs/<time>/recording/x.mcap   # a recording only

1. The bundle: `npm pack` of @foxglove/studio-base@1.48.0 and react/react-dom 17.0.2 (their UMD builds) into
   ~/.cache/facefind-viewer (FACEFIND_VIEWER_CACHE), each tarball checked against its pinned sha512 before use.
2. A static server on 127.0.0.1 (Range requests answered, for Foxglove's remote-file source): index.html and
   boot.js beside this file, the bundle, the layout, and the recording. The browser reaches nothing else: every
   request to another host is aborted (and counted).
3. The live view (?ds=foxglove-websocket) of a `facefind up` it starts, then that run's recording
   (?ds=remote-file, at the latest time the most cameras' latest frames had a face): real-time bounded waits
   until every camera panel shows its picture with the tau circle (a ring of saturated pixels of radius
   tau * (H + W) / H of the picture's side around its centre), face boxes are seen (saturated pixels off that
   ring: in one camera at least live, in every camera that had a face at that time in the recording) and the
   learner's plots have drawn lines (saturated pixels in their chart canvas, the legend's icons painted out).
   All from one screenshot of the page per look. A live check that runs out of time is judged by the
   recording: what each camera sent while the page was up (on a busy machine the actors may send nothing).
Exit 0 pass, 1 fail; without chromium, npm or Playwright it prints one `viewer-test: SKIPPED: reason` line and
exits 0. Screenshot of the live view: docs/results/liveview-foxglove.png (--screenshot).
"""

from __future__ import annotations

import argparse
import base64
import bisect
import contextlib
import hashlib
import http.server
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tarfile
import tempfile
import threading
import time
import urllib.parse
from dataclasses import dataclass, field
from pathlib import Path

from facefind_common.utils.net import free_port

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
LAYOUT = REPO / "docs" / "foxglove-layout.json"
SCREENSHOT = REPO / "docs" / "results" / "liveview-foxglove.png"
CHROMIUM = "/usr/bin/chromium"

# npm tarballs, pinned by the registry's sha512 integrity (checked here again before unpacking)
PACKAGES = {
    "studio": ("@foxglove/studio-base@1.48.0", "foxglove-studio-base-1.48.0.tgz",
               "sha512-EY8cYoHUm6VyTSVZBdfn5EJK2bRwTfAjH92H5wgAEcnKyeCUyKkxjgwbqO2jKwRJGa+7VPaEHHF167BzFh+N4A=="),
    "react": ("react@17.0.2", "react-17.0.2.tgz",
              "sha512-gnhPt75i/dq/z3/6q/0asP78D0u592D5L1pd7M8P+dck6Fu/jJeL6iVVK23fptSUZj8Vjf++7wXA8UNclGQcbA=="),
    "react-dom": ("react-dom@17.0.2", "react-dom-17.0.2.tgz",
                  "sha512-s4h96KtLDUQlsENhMn1ar8t2bEa+q/YAtj8pPPdIjPDGBDIVNsrD9aXNWqspUe6AzKCIG0C1HZZLqLV7qpOBGA=="),
}

CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run",
                 "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]  # WebGL on the CPU (SwiftShader)

IMAGE_PANELS = ("ImageViewPanel!actor0", "ImageViewPanel!actor1", "ImageViewPanel!bridge")
# filled within a minute of `up` (not the replay size: flat while the actors wait, its line can lie on the frame)
PLOT_PANELS = ("Plot!loss", "Plot!rate", "Plot!epsilon")
TAU_RING = 0.0625 * 2  # the tau circle's radius as a fraction of the picture's side: tau * (H + W) / H


class Skip(Exception):
    """Something this machine lacks (chromium, npm, Playwright): the test cannot run here."""


# ---------------------------------------------------------------------------------------------------------
# 1. The bundle, pinned and cached outside the repository


def cache_dir() -> Path:
    return Path(os.environ.get("FACEFIND_VIEWER_CACHE", Path.home() / ".cache" / "facefind-viewer"))


def integrity(path: Path) -> str:
    return "sha512-" + base64.b64encode(hashlib.sha512(path.read_bytes()).digest()).decode()


def ensure_bundle(cache: Path) -> dict[str, Path]:
    """{name: unpacked package folder}; fetches with `npm pack` only what the cache lacks."""
    cache.mkdir(parents=True, exist_ok=True)
    out = {}
    for name, (spec, tgz, pinned) in PACKAGES.items():
        folder = cache / f"{tgz[:-4]}"
        ok_mark = folder / ".facefind-verified"
        if ok_mark.exists() and ok_mark.read_text() == pinned:
            out[name] = folder / "package"
            continue
        path = cache / tgz
        if not path.exists() or integrity(path) != pinned:
            if shutil.which("npm") is None:
                raise Skip("npm not found (needed once to fetch the Foxglove Studio bundle)")
            r = subprocess.run(["npm", "pack", spec, "--pack-destination", str(cache), "--silent"],
                               capture_output=True, text=True, timeout=300)
            if r.returncode != 0 or not path.exists():
                raise Skip(f"npm pack {spec} failed: {(r.stderr or r.stdout).strip().splitlines()[-1:]}")
        got = integrity(path)
        if got != pinned:
            raise RuntimeError(f"{tgz}: sha512 {got} is not the pinned {pinned}")
        shutil.rmtree(folder, ignore_errors=True)
        with tarfile.open(path) as tar:
            tar.extractall(folder, filter="data")  # no links out, no absolute paths
        ok_mark.write_text(pinned)
        out[name] = folder / "package"
    return out


# ---------------------------------------------------------------------------------------------------------
# 2. A static server on 127.0.0.1 that answers Range requests

TYPES = {".js": "text/javascript", ".html": "text/html", ".json": "application/json", ".wasm": "application/wasm",
         ".png": "image/png", ".ttf": "font/ttf", ".mcap": "application/octet-stream", ".css": "text/css"}


class StaticHandler(http.server.BaseHTTPRequestHandler):
    routes: dict[str, Path] = {}  # URL prefix -> folder or file

    def log_message(self, *args) -> None:  # quiet
        pass

    def resolve(self) -> Path | None:
        path = urllib.parse.unquote(urllib.parse.urlsplit(self.path).path)
        for prefix, target in sorted(self.routes.items(), key=lambda kv: -len(kv[0])):
            if path == prefix and target.is_file():
                return target
            if prefix.endswith("/") and path.startswith(prefix) and target.is_dir():
                p = (target / path[len(prefix):]).resolve()
                if p.is_file() and p.is_relative_to(target.resolve()):
                    return p
        return None

    def do_HEAD(self) -> None:  # noqa: N802
        self.answer(body=False)

    def do_GET(self) -> None:  # noqa: N802
        self.answer(body=True)

    def answer(self, body: bool) -> None:
        p = self.resolve()
        if p is None:
            self.send_error(404)
            return
        size = p.stat().st_size
        start, end, status = 0, size - 1, 200
        m = re.fullmatch(r"bytes=(\d*)-(\d*)", self.headers.get("Range", "").strip())
        if m and (m.group(1) or m.group(2)):
            if m.group(1):
                start = int(m.group(1))
                end = min(int(m.group(2)), size - 1) if m.group(2) else size - 1
            else:  # the last N bytes
                start = max(0, size - int(m.group(2)))
            if start > end or start >= size:
                self.send_response(416)
                self.send_header("Content-Range", f"bytes */{size}")
                self.end_headers()
                return
            status = 206
        self.send_response(status)
        self.send_header("Content-Type", TYPES.get(p.suffix, "application/octet-stream"))
        self.send_header("Accept-Ranges", "bytes")
        self.send_header("Content-Length", str(end - start + 1))
        self.send_header("Cache-Control", "no-store")
        if status == 206:
            self.send_header("Content-Range", f"bytes {start}-{end}/{size}")
        self.end_headers()
        if body:
            with p.open("rb") as f, contextlib.suppress(ConnectionError):  # the browser may cancel a read
                f.seek(start)
                left = end - start + 1
                while left > 0 and (chunk := f.read(min(left, 1 << 20))):
                    self.wfile.write(chunk)
                    left -= len(chunk)


def serve(routes: dict[str, Path]) -> http.server.ThreadingHTTPServer:
    handler = type("Handler", (StaticHandler,), {"routes": routes})
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    server.daemon_threads = True
    threading.Thread(target=server.serve_forever, name="viewer-http", daemon=True).start()
    return server


# ---------------------------------------------------------------------------------------------------------
# 3. What the panels show (pixels)


def analyse_image_panel(img) -> dict:
    """The picture in an Image panel's canvas: its bounding box (pixels that differ from the panel's
    background), the tau circle (saturated pixels on a ring of TAU_RING * side around the picture's centre, in
    how many of 48 directions) and the face box (saturated pixels away from that ring)."""
    import cv2
    import numpy as np

    img = img.astype(np.int16)
    bg = img[2, 2]
    differs = np.abs(img - bg).sum(axis=2) > 24
    ys, xs = np.nonzero(differs)
    if len(xs) < 100:
        return {"picture": False, "ring": 0.0, "box_px": 0}
    x0, x1, y0, y1 = np.percentile(xs, 0.5), np.percentile(xs, 99.5), np.percentile(ys, 0.5), np.percentile(ys, 99.5)
    side = min(x1 - x0, y1 - y0)
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    hsv = cv2.cvtColor(img.astype(np.uint8), cv2.COLOR_BGR2HSV)
    saturated = (hsv[..., 1] > 110) & (hsv[..., 2] > 110)
    radius = TAU_RING * side
    hits = 0
    for a in np.linspace(0, 2 * np.pi, 48, endpoint=False):
        found = False
        for dr in np.arange(-0.25 * radius, 0.25 * radius + 0.5, 0.5):
            x, y = int(round(cx + (radius + dr) * np.cos(a))), int(round(cy + (radius + dr) * np.sin(a)))
            if 0 <= y < img.shape[0] and 0 <= x < img.shape[1] and saturated[y, x]:
                found = True
                break
        hits += found
    yy, xx = np.mgrid[0:img.shape[0], 0:img.shape[1]]
    dist = np.hypot(xx - cx, yy - cy)
    off_ring = saturated & (np.abs(dist - radius) > 0.35 * radius)
    inside = (xx >= x0) & (xx <= x1) & (yy >= y0) & (yy <= y1)
    return {"picture": bool(side > 40), "side": float(side), "ring": hits / 48,
            "box_px": int((off_ring & inside).sum())}


def image_ok(a: dict) -> bool:
    """A picture with the tau circle (drawn on every frame; the face box only where a face is in view)."""
    return a["picture"] and a["ring"] >= 0.6


def analyse_plot_panel(img) -> dict:
    """Lines in a Plot panel's chart canvas: its saturated pixels (axes, grid and labels are grey)."""
    import cv2

    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    return {"line_px": int(((hsv[..., 1] > 90) & (hsv[..., 2] > 90)).sum())}


def plot_ok(a: dict) -> bool:
    return a["line_px"] >= 10  # a plot without data has none; lines may lie under the legend


# ---------------------------------------------------------------------------------------------------------
# 4. The browser


@dataclass
class Check:
    name: str
    ok: bool = False
    seconds: float = 0.0
    wanted: tuple = ()
    panels: dict = field(default_factory=dict)
    pictured: set = field(default_factory=set)  # Image panels seen with a picture and the tau circle
    boxed: set = field(default_factory=set)  # ... and with a face box too
    plots_ok: bool = False
    peak_mb: float = 0.0  # the browser's memory, at its largest seen
    window_ns: tuple = (0, 0)  # wall-clock time of the check, from when the page first showed its panels
    blocked: list = field(default_factory=list)
    errors: list = field(default_factory=list)


PANEL_CANVASES = """(ids) => Object.fromEntries(ids.map((id) => {
  const el = document.querySelector(`[data-testid="panel-mouseenter-container ${id}"]`);
  if (!el) return [id, null];
  let best = null;
  for (const c of el.querySelectorAll("canvas")) {
    const r = c.getBoundingClientRect();
    if (!best || r.width * r.height > best.w * best.h) best = {x: r.x, y: r.y, w: r.width, h: r.height};
  }
  const icons = [...el.querySelectorAll("svg")].map((i) => i.getBoundingClientRect())
    .map((r) => ({x: r.x, y: r.y, w: r.width, h: r.height}));
  return [id, best && {...best, icons, waiting: el.innerText.includes("Waiting for images")}];
}))"""


def browser_mb() -> float:
    """The memory (proportional set size, MB) of this process's chromium descendants, as Linux's /proc says."""
    parent = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            with contextlib.suppress(OSError, ValueError, IndexError):
                parent[int(d.name)] = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
    total_kb = 0
    for pid in parent:
        p, seen = pid, 0
        while p in parent and p != os.getpid() and seen < 64:
            p, seen = parent[p], seen + 1
        if p != os.getpid():
            continue
        with contextlib.suppress(OSError):
            if "chromium" in os.readlink(f"/proc/{pid}/exe"):
                for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
                    if line.startswith("Pss:"):
                        total_kb += int(line.split()[1])
    return total_kb / 1024


def panel_canvases(page, panel_ids: tuple[str, ...]) -> tuple[bytes, dict]:
    """(one screenshot of the page as PNG, {panel id: (its largest canvas in that screenshot, BGR array;
    whether the panel says it waits for images)}) for the panels drawn so far. The icons over a Plot panel's
    canvas (a legend's coloured squares, error marks) are painted grey in its crop."""
    import cv2
    import numpy as np

    rects = page.evaluate(PANEL_CANVASES, list(panel_ids))
    png = page.screenshot(timeout=60_000)
    shot = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    out = {}
    for pid, r in rects.items():
        if r and r["w"] * r["h"] >= 400:
            x, y = max(0, int(r["x"])), max(0, int(r["y"]))
            crop = shot[y:y + int(r["h"]), x:x + int(r["w"])].copy()
            if pid not in IMAGE_PANELS:
                for i in r["icons"]:
                    ix, iy = int(i["x"]) - x, int(i["y"]) - y
                    crop[max(0, iy):max(0, iy + int(i["h"]) + 1), max(0, ix):max(0, ix + int(i["w"]) + 1)] = 128
            out[pid] = (crop, r["waiting"])
    return png, out


def check_view(browser, base: str, query: str, name: str, panels: tuple[str, ...], timeout_s: float,
               screenshot: Path | None, need_box: tuple[str, ...] = (), any_box: bool = False) -> Check:
    """Opens Foxglove on `query` with the layout and waits (real time, at most timeout_s) until each of `panels`
    has been seen right: an Image panel with its picture and the tau circle (and the face box, for those in
    `need_box`; for one of them at least, with `any_box`), a Plot panel with a line. The screenshot is the
    page when the most Image panels showed a box at once."""
    check = Check(name, wanted=panels)
    context = browser.new_context(viewport={"width": 1600, "height": 1000}, device_scale_factor=1)
    page = context.new_page()

    def route(r):
        host = urllib.parse.urlsplit(r.request.url).hostname
        if host in ("127.0.0.1", "localhost") or r.request.url.startswith(("data:", "blob:")):
            r.continue_()
        else:
            check.blocked.append(r.request.url)
            r.abort()

    page.route("**/*", route)
    page.on("pageerror", lambda e: check.errors.append(str(e)))
    images = [p for p in panels if p in IMAGE_PANELS]
    t0, t0_ns = time.monotonic(), time.time_ns()
    results: dict = {}
    pictured, boxed, best, done_at, drawn_ns = set(), set(), (-1, None), None, None

    def plots_ok() -> bool:
        return all(results.get(p, {}).get("ok") for p in panels if p not in IMAGE_PANELS)

    def done() -> bool:
        return (pictured >= set(images) and boxed >= set(need_box) and (boxed or not any_box or not images)
                and plots_ok())

    try:
        page.goto(f"{base}/?{query}&layoutId=facefind", wait_until="load", timeout=timeout_s * 1000)
        deadline = t0 + timeout_s
        while time.monotonic() < deadline:
            boot_error = page.evaluate("window.facefindBootError || null")
            if boot_error:
                check.errors.append(f"boot: {boot_error}")
                break
            boxes_now = 0
            check.peak_mb = max(check.peak_mb, browser_mb())
            try:
                png, crops = panel_canvases(page, panels)
            except Exception as e:  # noqa: BLE001 - a page still loading or re-rendering: look again
                if len(check.errors) < 10:
                    check.errors.append(f"look: {e}"[:300])
                crops = {}
            if crops and drawn_ns is None:
                drawn_ns = time.time_ns()  # the page shows its panels from now on
            for pid, (img, waiting) in crops.items():
                if pid in IMAGE_PANELS:
                    a = analyse_image_panel(img)
                    # Foxglove puts "Waiting for images" over the last picture it drew when it holds no
                    # current image (its coloured text would count as box pixels); the picture is still its own
                    a["waiting"] = waiting
                    a["ok"] = image_ok(a)
                    if a["ok"]:
                        pictured.add(pid)
                    if a["ok"] and not waiting and a["box_px"] >= 20:
                        boxed.add(pid)
                        boxes_now += 1
                elif results.get(pid, {}).get("ok"):
                    continue
                else:
                    a = analyse_plot_panel(img)
                    a["ok"] = plot_ok(a)
                a["at_s"] = round(time.monotonic() - t0, 1)
                results[pid] = a
            if screenshot is not None and boxes_now > best[0] and crops:
                best = (boxes_now, png)  # the very picture the boxes were counted in
            if done():
                done_at = done_at or time.monotonic()
                check.ok = True
                # a little longer for a screenshot with every camera's box (a camera may send no face)
                if screenshot is None or best[0] >= len(images) or time.monotonic() - done_at > 15:
                    break
            page.wait_for_timeout(300)
        for pid, a in results.items():
            if pid in IMAGE_PANELS:
                a.update(pictured=pid in pictured, boxed=pid in boxed, box_needed=pid in need_box)
        check.panels, check.pictured, check.boxed, check.plots_ok = results, pictured, boxed, plots_ok()
        if screenshot is not None and best[1] is not None:
            screenshot.parent.mkdir(parents=True, exist_ok=True)
            screenshot.write_bytes(best[1])
    finally:
        check.seconds, check.window_ns = time.monotonic() - t0, (drawn_ns or t0_ns, time.time_ns())
        context.close()
    return check


# ---------------------------------------------------------------------------------------------------------
# 5. A running `facefind up` and its recording


def wait_for(predicate, timeout_s: float, every_s: float = 0.5):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(every_s)
    return None


def start_up(run_dir: Path, time_budget: float) -> tuple[subprocess.Popen, int]:
    """`facefind up` on free ports, its output in run_dir/../up.log; returns it and the port asked for its
    live view."""
    port, view_port = free_port(), free_port()
    cmd = [sys.executable, "-c", "import sys; from facefind_common.cli import main; sys.exit(main())", "up",
           "--time-budget", str(time_budget), "--port", str(port), "--live-view-port", str(view_port),
           "--run-dir", str(run_dir),
           # A short warm-up and replay ratio 4 (not 2000 transitions and 32): the actors then wait for the
           # learner's updates only briefly and step 8x more per update, so the cameras keep sending frames on a
           # busy machine too, where a slow learner holds its actors for minutes (the view is under test here)
           "--set", "learning_starts=200", "--set", "update_every=8"]
    log = (run_dir.parent / "up.log").open("w")
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    return proc, view_port


def live_view_port(run_dir: Path) -> int | None:
    """The port the live view serves on, from its log (it takes a free one when the asked one is taken)."""
    log = run_dir / "logs" / "liveview.log"
    if not log.exists():
        return None
    m = re.search(r"on ws://[^:\s]+:(\d+)", log.read_text(errors="replace"))
    return int(m.group(1)) if m else None


def first_frames_logged(run_dir: Path) -> bool:
    """The live view has shown frames (its progress line counts them)."""
    log = run_dir / "logs" / "liveview.log"
    return log.exists() and re.search(r"frames[= ]+[1-9]", log.read_text(errors="replace")) is not None


def stop_up(proc: subprocess.Popen, timeout_s: float = 60) -> None:
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGINT)  # as Ctrl-C: the recorder closes its file
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)


def recording_file(run_dir: Path) -> Path | None:
    files = sorted((run_dir / "recording").glob("*.mcap"), key=lambda p: p.stat().st_size, reverse=True)
    return files[0] if files else None


def camera(panel_id: str) -> str:
    return panel_id.split("!")[1].replace("actor", "actor-")  # ImageViewPanel!actor0 -> actor-0


def seek_time(mcap_path: Path) -> tuple[str, tuple[str, ...], tuple[str, ...]] | None:
    """(RFC 3339 time, boxed, framed): the latest time in the recording at which the most cameras' latest frames
    had a face in view, the Image panels of those cameras (they show a box there) and of every camera with a
    frame by then; None when no frame had a face."""
    from mcap.reader import make_reader

    steps: dict[str, list[tuple[int, bool]]] = {}
    with mcap_path.open("rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            m = re.fullmatch(r"facefind/\w+/transitions/([^/]+)/step", channel.topic)
            if m:
                steps.setdefault(m.group(1), []).append((message.log_time, bool(json.loads(message.data)["face"])))
    for s in steps.values():
        s.sort()

    def showing_face(t: int) -> tuple[str, ...]:
        out = []
        for pid in IMAGE_PANELS:
            s = steps.get(camera(pid), [])
            i = bisect.bisect_right(s, (t, True)) - 1
            if i >= 0 and s[i][1]:
                out.append(pid)
        return tuple(out)

    candidates = sorted({t for s in steps.values() for t, face in s if face}, reverse=True)
    if not candidates:
        return None
    best = max(candidates, key=lambda t: len(showing_face(t)))  # the latest of the best
    # 1 ns after: that frame is the latest shown (a segment's frames are recorded microseconds apart)
    sec, ns = divmod(best + 1, 1_000_000_000)
    framed = tuple(p for p in IMAGE_PANELS if steps.get(camera(p)) and steps[camera(p)][0][0] <= best)
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(sec)) + f".{ns:09d}Z", showing_face(best), framed


def frames_during(mcap_path: Path, t0_ns: int, t1_ns: int) -> dict[str, tuple[int, int]]:
    """{Image panel: (frames, frames with a face)} each camera sent between t0 and t1 (the recording's log
    times: when the recorder received them, a moment before the live view showed them)."""
    from mcap.reader import make_reader

    out = {p: (0, 0) for p in IMAGE_PANELS}
    by_camera = {camera(p): p for p in IMAGE_PANELS}
    with mcap_path.open("rb") as f:
        for _, channel, message in make_reader(f).iter_messages(starting_at=t0_ns, ending_before=t1_ns):
            m = re.fullmatch(r"facefind/\w+/transitions/([^/]+)/step", channel.topic)
            if m and m.group(1) in by_camera:
                n, faces = out[by_camera[m.group(1)]]
                out[by_camera[m.group(1)]] = (n + 1, faces + bool(json.loads(message.data)["face"]))
    return out


def judge_live(check: Check, sent: dict[str, tuple[int, int]]) -> None:
    """A live check that timed out, judged by what the cameras sent meanwhile (from the run's recording): each
    camera that sent frames was shown with its picture and the tau circle, and a box was seen if they sent many
    faces (the view plays a segment's frames at 10 per second, so a face on a segment's inner frame is up for
    0.1 s: a few can fall between two looks; the recording check sees every camera's box deterministically)."""
    required = {p for p, (n, _) in sent.items() if n >= 3}
    faces = sum(f for _, f in sent.values())
    check.ok = bool(required) and check.pictured >= required and (bool(check.boxed) or faces < 20) and check.plots_ok
    check.name += f" (judged by what the cameras sent meanwhile, (frames, with a face): {sent})"
    if not required:
        check.name += ": no camera sent frames (is the machine too busy for `facefind up`?)"


# ---------------------------------------------------------------------------------------------------------


def report(check: Check) -> None:
    verdict = "ok" if check.ok else "FAILED"
    print(f"viewer-test: {check.name}: {verdict} in {check.seconds:.1f} s (browser at most {check.peak_mb:.0f} MB)",
          flush=True)
    for pid, a in check.panels.items():
        print(f"  {pid}: {json.dumps(a)}")
    missing = [p for p in check.wanted if p not in check.panels]
    if missing:
        print(f"  never drawn: {missing}")
    if check.blocked:
        print(f"  requests to other hosts (aborted): {len(check.blocked)}, e.g. {check.blocked[:3]}")
    for e in check.errors[:5]:
        print(f"  page error: {e[:300]}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="tests/viewer/run.py", description=__doc__.splitlines()[0])
    p.add_argument("--live", help="check this live view only (ws://host:port)")
    p.add_argument("--recording", type=Path, help="check this recording only (.mcap)")
    p.add_argument("--screenshot", type=Path, default=SCREENSHOT, help=f"of the live view (default {SCREENSHOT})")
    p.add_argument("--up-budget", type=float, default=600.0, help="`facefind up --time-budget` (stopped earlier)")
    p.add_argument("--wait", type=float, default=90.0, help="seconds each view may take to show everything")
    p.add_argument("--keep", type=Path, help="keep `facefind up`'s run folder and log here (default: a temporary one)")
    a = p.parse_args(argv)
    t_start = time.monotonic()
    try:
        if not Path(CHROMIUM).exists():
            raise Skip(f"{CHROMIUM} not found (apt-get install chromium)")
        try:
            from playwright.sync_api import sync_playwright
        except ImportError as e:
            raise Skip(f"Playwright not installed ({e}; pip install playwright)") from None
        packages = ensure_bundle(cache_dir())
    except Skip as e:
        print(f"viewer-test: SKIPPED: {e}", flush=True)
        return 0
    except RuntimeError as e:  # a tarball that is not the pinned one
        print(f"viewer-test: FAILED: {e}", flush=True)
        return 1
    routes = {"/": HERE / "index.html", "/boot.js": HERE / "boot.js", "/layout.json": LAYOUT,
              "/studio/": packages["studio"], "/react/": packages["react"], "/react-dom/": packages["react-dom"]}
    checks: list[Check] = []
    with tempfile.TemporaryDirectory(prefix="facefind-viewer-") as tmp:
        server = serve(routes)
        base = f"http://127.0.0.1:{server.server_address[1]}"
        up = None
        try:
            with sync_playwright() as pw:
                try:
                    browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
                except Exception as e:  # noqa: BLE001 - installed but does not start: a failure, said in one line
                    print(f"viewer-test: FAILED: {CHROMIUM} did not start: {str(e).splitlines()[0]}")
                    return 1
                recording = a.recording
                if a.live or not a.recording:
                    live = a.live
                    if live is None:
                        run_dir = (a.keep or Path(tmp)) / "run"
                        run_dir.parent.mkdir(parents=True, exist_ok=True)
                        up, _ = start_up(run_dir, a.up_budget)
                        got = wait_for(lambda: up.poll() is not None or
                                       (live_view_port(run_dir) and first_frames_logged(run_dir)),
                                       300)  # the first `up` on a machine renders its capture (about 90 s)
                        if not got or up.poll() is not None:
                            print(f"viewer-test: FAILED: `facefind up` showed no live-view frames "
                                  f"(rc {up.poll()}); its log:\n{(run_dir.parent / 'up.log').read_text()[-3000:]}")
                            return 1
                        live = f"ws://127.0.0.1:{live_view_port(run_dir)}"
                    checks.append(check_view(browser, base, f"ds=foxglove-websocket&ds.url={live}",
                                             f"live view {live}", IMAGE_PANELS + PLOT_PANELS, a.wait, a.screenshot,
                                             any_box=True))
                    if up is not None:
                        stop_up(up)
                        recording = recording_file(run_dir)
                        if recording is None:
                            print("viewer-test: FAILED: `facefind up` left no recording")
                            return 1
                        if not checks[-1].ok:  # a camera may have sent nothing meanwhile (a busy machine)
                            t0_ns, t1_ns = checks[-1].window_ns  # less the last 3 s: frames not yet shown
                            judge_live(checks[-1], frames_during(recording, t0_ns, t1_ns - 3_000_000_000))
                    report(checks[-1])
                if recording is not None:
                    routes["/recording.mcap"] = recording.resolve()
                    seek = seek_time(recording)
                    if seek is None:
                        print("viewer-test: FAILED: no camera in the recording ever had a face in view")
                        checks.append(Check("recording: a camera with a face"))
                    else:
                        at, boxes, framed = seek
                        query = f"ds=remote-file&ds.url={base}/recording.mcap&time={at}"
                        checks.append(check_view(browser, base, query, f"recording {recording.name} at {at}",
                                                 framed + PLOT_PANELS, a.wait, None, need_box=boxes))
                        report(checks[-1])
                browser.close()
        finally:
            if up is not None:
                stop_up(up)
            server.shutdown()
    ok = all(c.ok for c in checks) and bool(checks)
    shot = f"; screenshot {a.screenshot}" if a.screenshot.exists() and (a.live or not a.recording) else ""
    print(f"viewer-test: {'passed' if ok else 'FAILED'}: {sum(c.ok for c in checks)} of {len(checks)} views "
          f"in {time.monotonic() - t_start:.0f} s{shot}", flush=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
