"""PNG screenshots of the Rerun web viewer on a run's .rrd (or of an HTML page), taken with headless Chromium.

    .venv/bin/python scripts/rerun_screenshots.py [runs/latest/run.rrd] [--out docs/images/rerun_wall.png]
    .venv/bin/python scripts/rerun_screenshots.py REPORT_DIR/index.html --out docs/images/diagnosis_report.png

An .html argument is opened as a local file and captured whole (its full height).

Serves the file with ``rerun --serve-web --bind 127.0.0.1`` (loopback only), opens the viewer in headless
Chromium and drives it over the DevTools protocol on a pipe (``--remote-debugging-pipe``: no port, no
websocket library). The viewer is a WebAssembly app that keeps loading after the page's load event, so the
screenshot is taken after ``--settle-s`` seconds rather than on load. WebGL runs on SwiftShader (software), so no
GPU is needed. Exit 2 with a one-line message when Chromium or the file is missing.
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from urllib.parse import quote

ROOT = Path(__file__).resolve().parent.parent
BROWSERS = ("chromium", "chromium-browser", "google-chrome", "chrome")


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_listening(port: int, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise SystemExit(f"rerun_screenshots: nothing listens on 127.0.0.1:{port} after {timeout_s:.0f} s")


class DevTools:
    """Chrome DevTools protocol over --remote-debugging-pipe: NUL-terminated JSON on fds 3 (in) and 4 (out)."""

    def __init__(self, browser: str, width: int, height: int) -> None:
        to_browser_r, self._to_browser = os.pipe()
        self._from_browser, from_browser_w = os.pipe()
        args = [browser, "--headless=new", "--remote-debugging-pipe", f"--window-size={width},{height}",
                "--hide-scrollbars", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--no-first-run",
                "--disable-dev-shm-usage", f"--user-data-dir={Path('/tmp') / f'quakeloop-chromium-{os.getpid()}'}"]
        if os.geteuid() == 0:
            args.append("--no-sandbox")  # Chromium refuses to start its sandbox as root
        self.proc = subprocess.Popen(args, pass_fds=(3, 4), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.DEVNULL, start_new_session=True,
                                     preexec_fn=lambda: (os.dup2(to_browser_r, 3), os.dup2(from_browser_w, 4)))
        os.close(to_browser_r)
        os.close(from_browser_w)
        self._next_id = 0
        self._buf = b""

    def call(self, method: str, session: str | None = None, **params: object) -> dict:
        self._next_id += 1
        msg = {"id": self._next_id, "method": method, "params": params}
        if session:
            msg["sessionId"] = session
        os.write(self._to_browser, json.dumps(msg).encode() + b"\0")
        while True:
            reply = self._read()
            if reply.get("id") == self._next_id:
                if "error" in reply:
                    raise SystemExit(f"rerun_screenshots: {method}: {reply['error'].get('message')}")
                return reply.get("result", {})

    def _read(self) -> dict:
        while b"\0" not in self._buf:
            chunk = os.read(self._from_browser, 1 << 20)
            if not chunk:
                raise SystemExit("rerun_screenshots: Chromium closed its DevTools pipe (did it start?)")
            self._buf += chunk
        line, self._buf = self._buf.split(b"\0", 1)
        return json.loads(line)

    def close(self) -> None:
        try:
            os.killpg(self.proc.pid, signal.SIGTERM)
            self.proc.wait(10)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            os.killpg(self.proc.pid, signal.SIGKILL)
        os.close(self._to_browser)
        os.close(self._from_browser)


def screenshot(url: str, out: Path, browser: str, width: int, height: int, settle_s: float,
               full_page: bool = False) -> None:
    tools = DevTools(browser, width, height)
    try:
        target = tools.call("Target.createTarget", url="about:blank")["targetId"]
        session = tools.call("Target.attachToTarget", targetId=target, flatten=True)["sessionId"]
        tools.call("Emulation.setDeviceMetricsOverride", session, width=width, height=height,
                   deviceScaleFactor=1, mobile=False)
        tools.call("Page.navigate", session, url=url)
        time.sleep(settle_s)
        params: dict = {"format": "png"}
        if full_page:
            size = tools.call("Page.getLayoutMetrics", session)["cssContentSize"]
            params.update(captureBeyondViewport=True, clip={"x": 0, "y": 0, "width": width,
                                                            "height": size["height"], "scale": 1})
        png = tools.call("Page.captureScreenshot", session, **params)["data"]
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_bytes(base64.b64decode(png))
    finally:
        tools.close()


def serve(rrd: Path) -> tuple[subprocess.Popen, str]:
    """rerun --serve-web on loopback ports; returns (process, viewer URL)."""
    exe = Path(sys.executable).with_name("rerun")
    rerun = str(exe) if exe.exists() else shutil.which("rerun")
    if rerun is None:
        raise SystemExit("rerun_screenshots: the rerun binary is not on PATH; run `make install`")
    web, grpc = free_port(), free_port()
    proc = subprocess.Popen([rerun, "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(web),
                             "--port", str(grpc), str(rrd)], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    wait_listening(web, 30)
    wait_listening(grpc, 30)
    return proc, f"http://127.0.0.1:{web}/?url=" + quote(f"rerun+http://127.0.0.1:{grpc}/proxy", safe="")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("rrd", nargs="?", default="runs/latest/run.rrd", help="the .rrd to show (default: the last run)")
    p.add_argument("--out", default=str(ROOT / "docs" / "images" / "rerun_wall.png"), help="PNG to write")
    p.add_argument("--size", default="1920x1080", help="viewport WIDTHxHEIGHT (default 1920x1080)")
    p.add_argument("--settle-s", type=float, default=40.0, help="seconds to let the viewer load (default 40)")
    args = p.parse_args(argv)
    rrd = Path(args.rrd)
    if not rrd.is_file():
        print(f"rerun_screenshots: {rrd} not found; record one with `quakeloop run --rerun save`", file=sys.stderr)
        return 2
    browser = next((b for b in map(shutil.which, BROWSERS) if b), None)
    if browser is None:
        print("rerun_screenshots: no Chromium found; install it (Debian: apt-get install chromium, or "
              "scripts/install_system.sh --test)", file=sys.stderr)
        return 2
    width, height = (int(v) for v in args.size.lower().split("x"))
    if rrd.suffix.lower() == ".html":
        screenshot(rrd.resolve().as_uri(), Path(args.out), browser, width, height, min(args.settle_s, 5.0),
                   full_page=True)
        print(f"{args.out}: full-page screenshot of {rrd} at {width} px wide")
        return 0
    proc, url = serve(rrd)
    try:
        screenshot(url, Path(args.out), browser, width, height, args.settle_s)
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(10)
    print(f"{args.out}: {width}x{height} screenshot of {rrd} in the Rerun web viewer")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
