"""Load the built documentation site and a calibration report in headless Chromium.

    python .ci/browser_check.py --site SITE_DIR --fit FIT_DIR/fit.html --screenshots OUT

serves SITE_DIR and the folder of ``fit.html`` over ``http://127.0.0.1`` (Python's
``http.server``, one thread each) and loads, through ``chromedriver``'s W3C WebDriver
HTTP API (``urllib`` only, no client library), the site's index, one API page and the
report. A page fails on any browser console message of level SEVERE (uncaught
exceptions, ``console.error``, resources that did not load), on any request the server
answered with an error status, and on any ``<img>`` with no pixels (``naturalWidth`` 0);
the report fails too if it shows no figure at all. Each page's screenshot (the whole
page, cut at `MAX_HEIGHT` CSS pixels) is written to OUT as ``<page>.png``, beside
``chromedriver.log``. Exit status 1 with one line per failure.

Chromium and its driver are Debian's ``chromium`` and ``chromium-driver`` (``.ci/run``
installs them); ``--chromium`` and ``--chromedriver`` name other binaries.
"""

import argparse
import base64
import functools
import http.server
import json
import os
import pathlib
import shutil
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.parse
import urllib.request

#: Window width and first-screen height (CSS pixels): a desktop layout, with navigation.
WIDTH, HEIGHT = 1280, 1000
#: Screenshots stop here: an API page is tens of thousands of pixels long.
MAX_HEIGHT = 6000
#: Seconds to let a page's scripts run after its load event (the search index, the
#: material theme's deferred work), so that their errors reach the log.
SETTLE = 1.0

#: (name, page, served folder, minimum <img> count): the site's index, an API page
#: rendered by mkdocstrings, and the calibration report.
PAGES = [
    ("index", "", "site", 0),
    ("api_simulation", "api/simulation/", "site", 0),
    ("fit", "fit.html", "fit", 1),
]

_IMAGES = """return Array.from(document.images, i => [i.getAttribute('src'), i.complete,
    i.naturalWidth]);"""
_IMAGES_DONE = "return Array.from(document.images).every(i => i.complete);"
_RESOURCES = "return performance.getEntriesByType('resource').map(e => e.name);"
_HAS_ICON = "return document.querySelector('link[rel~=icon]') !== null;"


class _Handler(http.server.SimpleHTTPRequestHandler):
    """Serves one folder and records each request answered with an error status."""

    def __init__(self, *args, errors: list, **kwargs):
        self._errors = errors
        super().__init__(*args, **kwargs)

    def log_request(self, code="-", size="-"):
        if isinstance(code, int) and code >= 400:
            self._errors.append(f"HTTP {code} for {self.path}")

    def log_message(self, format, *args):  # quiet: errors are reported per page
        pass


def _serve(directory: pathlib.Path, errors: list) -> tuple[http.server.HTTPServer, str]:
    handler = functools.partial(_Handler, directory=str(directory), errors=errors)
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server, f"http://127.0.0.1:{server.server_address[1]}/"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class WebDriver:
    """The few W3C WebDriver commands used here, plus chromedriver's log and CDP ones."""

    def __init__(self, chromedriver: str, chromium: str, log: pathlib.Path):
        port = _free_port()
        self._url = f"http://127.0.0.1:{port}"
        self._log = open(log, "w")  # noqa: SIM115 (closed in quit)
        self._proc = subprocess.Popen([chromedriver, f"--port={port}"], stdout=self._log,
                                      stderr=subprocess.STDOUT)  # fmt: skip
        deadline = time.monotonic() + 20
        while True:
            try:
                if self._call("GET", "/status")["ready"]:
                    break
            except OSError:
                pass
            if self._proc.poll() is not None or time.monotonic() > deadline:
                self.quit()
                raise RuntimeError(f"{chromedriver} did not start (its log: {log})")
            time.sleep(0.1)
        args = ["--headless=new", f"--window-size={WIDTH},{HEIGHT}", "--hide-scrollbars",
                "--disable-dev-shm-usage", "--no-first-run", "--disable-extensions"]  # fmt: skip
        if os.geteuid() == 0:  # Chromium refuses to run as root inside its sandbox
            args.append("--no-sandbox")
        caps = {
            "browserName": "chrome",
            "goog:chromeOptions": {"binary": chromium, "args": args},
            "goog:loggingPrefs": {"browser": "ALL"},
            "timeouts": {"pageLoad": 60_000, "script": 30_000},
        }
        try:
            session = self._call("POST", "/session", {"capabilities": {"alwaysMatch": caps}})
            self._session = "/session/" + session["sessionId"]
        except Exception:
            self.quit()
            raise

    def _call(self, method: str, path: str, body: dict | None = None):
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(self._url + path, data=data, method=method,
                                     headers={"Content-Type": "application/json"})  # fmt: skip
        try:
            with urllib.request.urlopen(req, timeout=120) as r:
                return json.load(r)["value"]
        except urllib.error.HTTPError as e:
            try:
                value = json.load(e)["value"]
                reason = f"{value['error']}: {value['message'].splitlines()[0]}"
            except (ValueError, KeyError, TypeError, IndexError):
                reason = f"HTTP {e.code}"
            raise RuntimeError(f"WebDriver {method} {path}: {reason}") from None

    def get(self, url: str) -> None:
        """Load `url`; returns after its load event (images included)."""
        self._call("POST", self._session + "/url", {"url": url})

    def script(self, source: str):
        return self._call("POST", self._session + "/execute/sync", {"script": source, "args": []})

    def browser_log(self) -> list[dict]:
        """The console messages since the last call (``level``, ``message``)."""
        return self._call("POST", self._session + "/se/log", {"type": "browser"})

    def cdp(self, cmd: str, params: dict | None = None) -> dict:
        body = {"cmd": cmd, "params": params or {}}
        return self._call("POST", self._session + "/goog/cdp/execute", body)

    def screenshot(self, path: pathlib.Path) -> None:
        """The whole page, up to `MAX_HEIGHT` CSS pixels."""
        size = self.cdp("Page.getLayoutMetrics")["cssContentSize"]
        clip = {"x": 0, "y": 0, "width": WIDTH, "height": min(size["height"], MAX_HEIGHT),
                "scale": 1}  # fmt: skip
        shot = self.cdp("Page.captureScreenshot",
                        {"format": "png", "captureBeyondViewport": True, "clip": clip})  # fmt: skip
        path.write_bytes(base64.b64decode(shot["data"]))

    def quit(self) -> None:
        try:
            if hasattr(self, "_session"):
                self._call("DELETE", self._session)
        except (OSError, RuntimeError):
            pass
        self._proc.terminate()
        try:
            self._proc.wait(10)
        except subprocess.TimeoutExpired:
            self._proc.kill()
        self._log.close()


def _check_page(driver: WebDriver, name: str, url: str, min_images: int,
                server_errors: list, out: pathlib.Path) -> list[str]:  # fmt: skip
    failures = []
    driver.browser_log()  # drop what an earlier page left
    server_errors.clear()
    driver.get(url)
    deadline = time.monotonic() + 10
    while not driver.script(_IMAGES_DONE) and time.monotonic() < deadline:
        time.sleep(0.1)
    time.sleep(SETTLE)
    entries = driver.browser_log()
    for e in entries:
        if e["level"] == "WARNING":
            print(f"{name}: console warning (not a failure): {e['message']}", flush=True)
    log = [e["message"] for e in entries if e["level"] == "SEVERE"]
    # Chromium asks for /favicon.ico of a page that names no icon (fit.html, opened as a
    # file, asks nothing): not a request of the page's own.
    if not driver.script(_HAS_ICON):
        icon = urllib.parse.urljoin(url, "/favicon.ico")
        server_errors = [e for e in server_errors if not e.endswith(" /favicon.ico")]
        log = [m for m in log if not m.startswith(icon + " ")]
    failures += [f"{name} ({url}): console: {m}" for m in log]
    failures += [f"{name} ({url}): {e}" for e in server_errors]
    for resource in driver.script(_RESOURCES):
        if not resource.startswith(("http://127.0.0.1:", "data:", "blob:")):
            failures.append(f"{name} ({url}): loads {resource} from another host (offline, "
                            "it would be missing)")  # fmt: skip
    images = driver.script(_IMAGES)
    for src, complete, width in images:
        if not complete or width == 0:
            failures.append(f"{name} ({url}): image {src!r} did not load")
    if len(images) < min_images:
        failures.append(f"{name} ({url}): {len(images)} images, expected at least {min_images}")
    driver.screenshot(out / f"{name}.png")
    print(f"{name}: {url}: {len(images)} images, {len(failures)} failures; "
          f"screenshot {out / (name + '.png')}", flush=True)  # fmt: skip
    return failures


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--site", type=pathlib.Path, required=True, help="built site (mkdocs)")
    p.add_argument("--fit", type=pathlib.Path, required=True, help="a calibration's fit.html")
    p.add_argument("--screenshots", type=pathlib.Path, required=True, help="folder for PNGs")
    p.add_argument("--chromium", default=shutil.which("chromium"), help="browser binary")
    p.add_argument("--chromedriver", default=shutil.which("chromedriver"), help="its driver")
    args = p.parse_args(argv)
    for what, path in [("chromium", args.chromium), ("chromedriver", args.chromedriver)]:
        if not path:
            p.error(f"no {what} on PATH (Debian: apt-get install chromium chromium-driver)")
    if not (args.site / "index.html").is_file():
        p.error(f"--site {args.site}: no index.html (build it with mkdocs build)")
    if args.fit.name != "fit.html" or not args.fit.is_file():
        p.error(f"--fit {args.fit}: not a fit.html file (mole-jax calibrate writes one)")
    args.screenshots.mkdir(parents=True, exist_ok=True)

    started = time.perf_counter()
    errors: list[str] = []
    servers = {}
    for key, folder in [("site", args.site), ("fit", args.fit.parent)]:
        servers[key] = _serve(folder.resolve(), errors)
    failures = []
    try:
        driver = WebDriver(args.chromedriver, args.chromium, args.screenshots / "chromedriver.log")
        try:
            for name, page, key, min_images in PAGES:
                url = servers[key][1] + page
                failures += _check_page(driver, name, url, min_images, errors, args.screenshots)
        finally:
            driver.quit()
    except RuntimeError as e:  # the browser or its driver, not a page
        failures.append(f"browser: {e}")
    finally:
        for server, _ in servers.values():
            server.shutdown()
    for failure in failures:
        print("FAIL " + failure, file=sys.stderr)
    print(f"browser check: {len(PAGES)} pages, {len(failures)} failures, "
          f"{time.perf_counter() - started:.1f} s")  # fmt: skip
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
