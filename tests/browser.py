"""Headless Chromium driven over the DevTools protocol, for the tests that check what a
Meshcat page shows.

Chromium's one-shot ``--screenshot`` takes its picture at the page's load event, before
Meshcat's scene has arrived over its websocket, and ``--virtual-time-budget`` can wait
forever on a page whose websocket never goes quiet (a live ``apc live`` page).  Driving
the browser over ``--remote-debugging-pipe`` (JSON messages separated by NUL bytes on file
descriptors 3 and 4, as Puppeteer does) lets a test wait, with a bounded time, until the
page's own JavaScript says the scene is there, and only then take the screenshot.
"""

from __future__ import annotations

import base64
import json
import os
import select
import shutil
import subprocess
import tempfile
import time

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")

MESH_COUNT = ("(() => { if (typeof viewer === 'undefined') return 0; let n = 0; "
              "viewer.scene.traverse(o => { if (o.isMesh && o.visible) n++; }); return n; })()")
"""JavaScript: the number of visible meshes in a Meshcat page's three.js scene (Drake's
meshcat.html names its viewer ``viewer``); the empty scene has none."""


VIEWER_READY = "typeof viewer === 'undefined' ? 0 : 1"
"""JavaScript: 1 once a Meshcat page's viewer exists (for pages with an empty scene)."""


class BrowserError(RuntimeError):
    """Chromium did not answer, or a DevTools command failed."""


class _Pipe:
    def __init__(self, proc, write_fd: int, read_fd: int):
        self.proc, self.write_fd, self.read_fd = proc, write_fd, read_fd
        self.buffer = b""
        self.next_id = 0

    def command(self, method: str, params: dict | None = None, session: str | None = None,
                timeout: float = 30.0) -> dict:
        self.next_id += 1
        message = {"id": self.next_id, "method": method, "params": params or {}}
        if session:
            message["sessionId"] = session
        os.write(self.write_fd, json.dumps(message).encode() + b"\0")
        deadline = time.monotonic() + timeout
        while True:
            while b"\0" in self.buffer:
                raw, self.buffer = self.buffer.split(b"\0", 1)
                reply = json.loads(raw)
                if reply.get("id") == self.next_id:
                    if "error" in reply:
                        raise BrowserError(f"{method}: {reply['error']}")
                    return reply.get("result", {})
            left = deadline - time.monotonic()
            if left <= 0:
                raise BrowserError(f"{method}: no answer within {timeout} s")
            ready, _, _ = select.select([self.read_fd], [], [], left)
            if ready:
                chunk = os.read(self.read_fd, 1 << 20)
                if not chunk:
                    raise BrowserError(f"{method}: Chromium closed its pipe "
                                       f"(exit {self.proc.poll()})")
                self.buffer += chunk


def screenshot(url: str, path, ready_js: str = MESH_COUNT, ready_min: float = 1,
               size=(1280, 800), timeout: float = 90.0, settle: float = 1.0) -> float:
    """Open ``url`` in headless Chromium, wait until the JavaScript expression
    ``ready_js`` evaluates to at least ``ready_min`` (at most ``timeout`` s, else
    :class:`BrowserError`), let the page draw for ``settle`` s, and write a PNG
    screenshot of ``size`` pixels to ``path``.  Returns the value ``ready_js`` had."""
    if CHROMIUM is None:
        raise BrowserError("Chromium is not installed")
    to_chrome_r, to_chrome_w = os.pipe()
    from_chrome_r, from_chrome_w = os.pipe()
    profile = tempfile.mkdtemp(prefix="apc-chromium-")
    # Chromium reads commands from fd 3 and writes replies to fd 4
    def child_fds():
        os.dup2(to_chrome_r, 3)
        os.dup2(from_chrome_w, 4)

    proc = subprocess.Popen(
        [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         f"--user-data-dir={profile}", f"--window-size={size[0]},{size[1]}",
         "--remote-debugging-pipe", "about:blank"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, pass_fds=(3, 4),
        preexec_fn=child_fds)
    os.close(to_chrome_r)
    os.close(from_chrome_w)
    pipe = _Pipe(proc, to_chrome_w, from_chrome_r)
    try:
        target = pipe.command("Target.createTarget", {"url": "about:blank"})["targetId"]
        session = pipe.command("Target.attachToTarget",
                               {"targetId": target, "flatten": True})["sessionId"]
        pipe.command("Emulation.setDeviceMetricsOverride",
                     {"width": size[0], "height": size[1], "deviceScaleFactor": 1,
                      "mobile": False}, session)
        pipe.command("Page.enable", session=session)
        pipe.command("Page.navigate", {"url": url}, session)
        deadline, value = time.monotonic() + timeout, None
        while True:
            result = pipe.command("Runtime.evaluate",
                                  {"expression": ready_js, "returnByValue": True}, session)
            value = result.get("result", {}).get("value")
            if isinstance(value, (int, float)) and value >= ready_min:
                break
            if time.monotonic() > deadline:
                raise BrowserError(f"the page did not get ready within {timeout} s "
                                   f"({ready_js!r} gave {value!r})")
            time.sleep(0.5)
        time.sleep(settle)
        shot = pipe.command("Page.captureScreenshot", {"format": "png"}, session, timeout=60)
        with open(path, "wb") as f:
            f.write(base64.b64decode(shot["data"]))
        return value
    finally:
        try:
            pipe.command("Browser.close", timeout=5)
        except (BrowserError, OSError):
            pass
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        os.close(to_chrome_w)
        os.close(from_chrome_r)
        shutil.rmtree(profile, ignore_errors=True)


def saturated_pixels(path) -> int:
    """Pixels of a PNG with a strong colour (max - min channel > 0.35): the robot's red
    and blue rotors, the force arrow; Meshcat's empty scene is grey apart from its axes."""
    import matplotlib.image
    import numpy as np

    img = matplotlib.image.imread(path)[..., :3]
    return int(np.sum(img.max(axis=-1) - img.min(axis=-1) > 0.35))


def changed_fraction(path_a, path_b, threshold: float = 0.1) -> float:
    """The fraction of pixels whose colour differs by more than ``threshold`` (in any
    channel, 0-1) between two PNGs of the same size."""
    import matplotlib.image
    import numpy as np

    a = matplotlib.image.imread(path_a)[..., :3]
    b = matplotlib.image.imread(path_b)[..., :3]
    return float(np.mean(np.abs(a - b).max(axis=-1) > threshold))
