"""Open a report in headless Chromium and look at it: screenshot, console errors, timing.

Used by the browser test and by the script that makes the README's screenshots. It talks
the Chrome DevTools Protocol over ``--remote-debugging-pipe`` (file descriptors 3 and 4 of
the browser, NUL-terminated JSON messages), so it needs no web-socket library and opens
no port.

What is recorded:

- every JavaScript exception (``Runtime.exceptionThrown``), every ``console.error``
  (``Runtime.consoleAPICalled``) and every error-level browser log entry
  (``Log.entryAdded``) — the "no JavaScript errors" check;
- every URL the page requests (``Network.requestWillBeSent``) — the "works offline" check:
  the network is also cut twice over, by ``Network.emulateNetworkConditions(offline)`` and
  by a proxy on a closed port, so a report that needed a CDN would fail visibly;
- the seconds from navigation until the page's ready expression is true (the report sets
  ``window.needlenavReady`` once every Plotly figure has been drawn) — "time to open";
- a PNG screenshot of the whole page, and optionally of one element.

There is no GPU on the build machines: since Chromium 144 WebGL falls back to software
(SwiftShader) only with ``--enable-unsafe-swiftshader``, which is therefore always passed.
"""

from __future__ import annotations

import base64
import json
import os
import select
import shutil
import signal
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")

BASE_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--enable-unsafe-swiftshader",
    "--use-angle=swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-default-apps",
    "--disable-extensions",
    "--no-first-run",
    "--no-default-browser-check",
    "--hide-scrollbars",
    "--mute-audio",
    # any network request that escapes the offline emulation goes to a closed port
    "--proxy-server=http://127.0.0.1:9",
    "--proxy-bypass-list=<-loopback>",
)


def find_chromium() -> str | None:
    """The path of a Chromium executable on PATH, or None."""
    for name in CHROMIUM_NAMES:
        path = shutil.which(name)
        if path:
            return path
    return None


@dataclass(frozen=True)
class PageRun:
    """What one visit of a page showed.

    ``screenshot_png``: PNG of the whole page; ``element_png``: PNG of the element asked
    for (or None). ``errors``: JavaScript exceptions, console errors and error-level log
    entries, one string each. ``requests``: every URL requested. ``seconds_to_ready``:
    navigation to ready (None when the page never became ready).
    """

    screenshot_png: bytes
    element_png: bytes | None
    errors: tuple[str, ...]
    warnings: tuple[str, ...]
    requests: tuple[str, ...]
    seconds_to_ready: float | None
    page_height_px: int
    values: dict  # expression name -> its JSON value, evaluated once the page is ready


class BrowserError(RuntimeError):
    """Chromium could not be started or stopped answering."""


class _Pipe:
    """A DevTools connection over two pipes to one browser process."""

    def __init__(self, to_browser: int, from_browser: int):
        self._out = to_browser
        self._in = from_browser
        self._buffer = b""
        self._next_id = 0
        self.events: list[dict] = []

    def send(self, method: str, params: dict | None = None, session: str | None = None,
             timeout_s: float = 60.0) -> dict:
        self._next_id += 1
        message = {"id": self._next_id, "method": method, "params": params or {}}
        if session:
            message["sessionId"] = session
        data = json.dumps(message).encode() + b"\0"
        while data:
            written = os.write(self._out, data)
            data = data[written:]
        wanted = self._next_id
        deadline = time.monotonic() + timeout_s
        while True:
            reply = None
            for msg in self._read(deadline):  # keep every event of the batch, not only those before the reply
                if msg.get("id") == wanted:
                    reply = msg
                else:
                    self.events.append(msg)
            if reply is not None:
                if "error" in reply:
                    raise BrowserError(f"{method}: {reply['error'].get('message')}")
                return reply.get("result", {})

    def pump(self, seconds: float) -> None:
        """Collect events for ``seconds``."""
        deadline = time.monotonic() + seconds
        try:
            while True:
                self.events.extend(self._read(deadline))
        except TimeoutError:
            pass

    def _read(self, deadline: float) -> list[dict]:
        while b"\0" not in self._buffer:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise TimeoutError
            ready, _, _ = select.select([self._in], [], [], remaining)
            if not ready:
                raise TimeoutError
            chunk = os.read(self._in, 1 << 20)
            if not chunk:
                raise BrowserError("Chromium closed the DevTools pipe (it crashed or exited)")
            self._buffer += chunk
        *messages, self._buffer = self._buffer.split(b"\0")
        return [json.loads(m) for m in messages if m]


def _describe_exception(params: dict) -> str:
    details = params.get("exceptionDetails", {})
    exc = details.get("exception", {})
    text = exc.get("description") or details.get("text") or "exception"
    return f"exception: {text.splitlines()[0] if text else text} ({details.get('url', '')}:{details.get('lineNumber', '')})"


def open_page(
    html_path: str | os.PathLike,
    *,
    width: int = 1400,
    height: int = 900,
    ready_expression: str = "window.needlenavReady === true",
    timeout_s: float = 180.0,
    settle_s: float = 1.5,
    element_selector: str | None = None,
    full_page: bool = True,
    chromium: str | None = None,
    expressions: dict | None = None,
) -> PageRun:
    """Load ``html_path`` in a fresh headless Chromium, with the network off, and look at it."""
    chromium = chromium or find_chromium()
    if chromium is None:
        raise BrowserError("no Chromium executable on PATH")
    url = Path(html_path).resolve().as_uri()
    profile = tempfile.mkdtemp(prefix="needlenav-chromium-")
    to_r, to_w = os.pipe()
    from_r, from_w = os.pipe()
    log_fd = os.open(os.path.join(profile, "chromium.log"), os.O_WRONLY | os.O_CREAT, 0o600)
    devnull = os.open(os.devnull, os.O_RDONLY)
    argv = [chromium, *BASE_FLAGS, "--remote-debugging-pipe", f"--user-data-dir={profile}",
            f"--window-size={width},{height}", "about:blank"]
    actions = [
        (os.POSIX_SPAWN_DUP2, devnull, 0),
        (os.POSIX_SPAWN_DUP2, log_fd, 1),
        (os.POSIX_SPAWN_DUP2, log_fd, 2),
        (os.POSIX_SPAWN_DUP2, to_r, 3),
        (os.POSIX_SPAWN_DUP2, from_w, 4),
    ]
    # own process group, so that stopping it also stops the renderer and GPU processes
    pid = os.posix_spawn(chromium, argv, os.environ, file_actions=actions, setpgroup=0)
    for fd in (to_r, from_w, log_fd, devnull):
        os.close(fd)
    pipe = _Pipe(to_w, from_r)
    try:
        return _visit(pipe, url, width, height, ready_expression, timeout_s, settle_s,
                      element_selector, full_page, dict(expressions or {}))
    finally:
        try:
            pipe.send("Browser.close", timeout_s=10)
        except (BrowserError, TimeoutError, OSError):
            pass
        _stop(pid)
        os.close(to_w)
        os.close(from_r)
        shutil.rmtree(profile, ignore_errors=True)


def _stop(pid: int) -> None:
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        done, _ = os.waitpid(pid, os.WNOHANG)
        if done:
            break
        time.sleep(0.1)
    else:
        try:
            os.killpg(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        os.waitpid(pid, 0)
    try:  # leftover helpers of this browser only (its process group)
        os.killpg(pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass


def _visit(pipe: _Pipe, url, width, height, ready_expression, timeout_s, settle_s,
           element_selector, full_page, expressions) -> PageRun:
    target = pipe.send("Target.createTarget", {"url": "about:blank"})["targetId"]
    session = pipe.send("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]

    def call(method, params=None, timeout=60.0):
        return pipe.send(method, params, session=session, timeout_s=timeout)

    for domain in ("Runtime", "Log", "Page", "Network"):
        call(f"{domain}.enable")
    call("Network.emulateNetworkConditions",
         {"offline": True, "latency": 0, "downloadThroughput": -1, "uploadThroughput": -1})
    call("Emulation.setDeviceMetricsOverride",
         {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False})
    start = time.monotonic()
    call("Page.navigate", {"url": url})
    seconds_to_ready = None
    deadline = start + timeout_s
    while time.monotonic() < deadline:
        value = call("Runtime.evaluate", {"expression": f"Boolean({ready_expression})",
                                          "returnByValue": True})
        if value.get("result", {}).get("value") is True:
            seconds_to_ready = time.monotonic() - start
            break
        pipe.pump(0.1)
    page_height = height
    if full_page:
        got = call("Runtime.evaluate", {"expression": "document.documentElement.scrollHeight",
                                        "returnByValue": True})
        page_height = int(got.get("result", {}).get("value") or height)
        page_height = max(height, min(page_height, 16000))
        call("Emulation.setDeviceMetricsOverride",
             {"width": width, "height": page_height, "deviceScaleFactor": 1, "mobile": False})
    pipe.pump(settle_s)  # let WebGL redraw at the new size and late errors arrive
    shot = call("Page.captureScreenshot", {"format": "png"}, timeout=120)
    screenshot = base64.b64decode(shot["data"])
    element_png = None
    if element_selector:
        # bring the element into the viewport: an off-screen WebGL canvas is not composited
        call("Runtime.evaluate", {"expression": "document.querySelector(%s).scrollIntoView()"
                                  % json.dumps(element_selector)})
        pipe.pump(min(settle_s, 1.0))
        box = call("Runtime.evaluate", {
            "expression": ("(() => { const r = document.querySelector(%s).getBoundingClientRect();"
                           " return [r.left + window.scrollX, r.top + window.scrollY, r.width, r.height]; })()"
                           % json.dumps(element_selector)),
            "returnByValue": True}).get("result", {}).get("value")
        if box and box[2] > 0 and box[3] > 0:
            clip = {"x": box[0], "y": box[1], "width": box[2], "height": box[3], "scale": 1}
            element_png = base64.b64decode(call("Page.captureScreenshot",
                                                {"format": "png", "clip": clip}, timeout=120)["data"])
    values = {}
    for name, expression in expressions.items():
        got = call("Runtime.evaluate", {"expression": expression, "returnByValue": True})
        values[name] = got.get("result", {}).get("value")
    pipe.pump(0.2)
    errors, warnings, requests = [], [], []
    for event in pipe.events:
        method, params = event.get("method"), event.get("params", {})
        if method == "Runtime.exceptionThrown":
            errors.append(_describe_exception(params))
        elif method == "Runtime.consoleAPICalled":
            text = " ".join(str(a.get("value", a.get("description", ""))) for a in params.get("args", []))
            if params.get("type") in ("error", "assert"):
                errors.append(f"console.{params.get('type')}: {text}")
            elif params.get("type") == "warning":
                warnings.append(f"console.warn: {text}")
        elif method == "Log.entryAdded":
            entry = params.get("entry", {})
            line = f"log[{entry.get('source')}]: {entry.get('text')} {entry.get('url', '')}".strip()
            (errors if entry.get("level") == "error" else warnings).append(line)
        elif method == "Network.requestWillBeSent":
            requests.append(params.get("request", {}).get("url", ""))
    return PageRun(
        screenshot_png=screenshot,
        element_png=element_png,
        errors=tuple(errors),
        warnings=tuple(warnings),
        requests=tuple(requests),
        seconds_to_ready=seconds_to_ready,
        page_height_px=page_height,
        values=values,
    )


def png_pixels(png: bytes):
    """ndarray(H,W,C) uint8 of a PNG (Pillow, which matplotlib depends on)."""
    import io

    import numpy as np
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))
