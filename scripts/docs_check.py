"""Check the built documentation site in a real browser (headless Chromium).

Usage: python scripts/docs_check.py [--site site] [--out outputs/docs_check] [--all] [PAGE ...]

1. Every built HTML file is scanned: no ``<script src>`` or ``<link href>`` (stylesheets,
   fonts, icons, preloads) may point off the site, so that it works with no network.
2. The site is served on 127.0.0.1 (a free port) and each page (by default the home page, a
   guide with equations, the policy tutorial, an API page and the Results page; with
   ``--all``, every other page after them) is opened in headless Chromium, ``--jobs`` tabs at
   once, driven over its DevTools protocol on a pipe (``--remote-debugging-pipe``; the
   standard library only). A page fails on a console error or an uncaught exception, on
   any HTTP error (404 included) or failed request for the page or anything it loads, on a
   request that leaves the site, on a broken image (``naturalWidth == 0``), on maths left
   unrendered (an ``arithmatex`` element without ``mjx-container``, raw ``$$``, ``\\(``,
   ``\\[`` or ``\\begin{`` in the text outside code) or rendered as a MathJax error, and, for
   a page marked ``=maths``, on no rendered maths at all. An error status in the server's own
   log that no page's report names fails the check too.
3. A screenshot of each page goes to ``--out`` (``<page>.png``) with ``report.json``.

A PAGE is a path under the site (``aml/``), optionally followed by ``=maths``. Chromium is
``--chromium``, else ``$CHROMIUM``, else ``chromium`` / ``chromium-browser`` / ``google-chrome``
on PATH (``bash scripts/setup.sh docs`` installs Debian's). Exit status 0 when every check
passes, 1 when one fails, 2 when the check could not run (no site, no Chromium).
"""

from __future__ import annotations

import argparse
import base64
import fcntl
import functools
import json
import os
import queue
import re
import shutil
import signal
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import ClassVar
from urllib.parse import urlsplit

DEFAULT_PAGES = ("=", "aml/=maths", "policy/", "api/aml/", "results/")
CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--no-default-browser-check",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-extensions",
    "--disable-features=Translate,MediaRouter,OptimizationHints",
    "--metrics-recording-only",
    "--mute-audio",
    "--hide-scrollbars",
    "--remote-debugging-pipe",
)
WIDTH, HEIGHT, MAX_SHOT_HEIGHT = 1280, 900, 8000

# Runs in the page after its load event: waits for MathJax's first typeset, the fonts and the
# images, then reports what the checks need.
PAGE_PROBE = r"""
(async () => {
  const wait = (ms) => new Promise((r) => setTimeout(r, ms));
  const within = (p, ms) => Promise.race([p, wait(ms)]);
  const mj = window.MathJax;
  const mathjaxLoaded = !!(mj && mj.startup && mj.startup.promise);
  if (mathjaxLoaded) await within(mj.startup.promise, 20000);
  for (const img of document.images) img.loading = "eager";
  const settled = (img) => img.complete ? null : new Promise((r) => {
    img.addEventListener("load", r);
    img.addEventListener("error", r);
  });
  await within(Promise.all([...document.images].map(settled)), 15000);
  await within(document.fonts.ready, 10000);
  await wait(250);
  const text = (root) => {
    const c = root.cloneNode(true);
    c.querySelectorAll("pre, code, script, style, textarea, mjx-container")
      .forEach((e) => e.remove());
    return c.textContent;
  };
  const main = document.querySelector("article") || document.body;
  const raw = [];
  for (const token of ["$$", "\\(", "\\[", "\\begin{"]) {
    const t = text(main), i = t.indexOf(token);
    if (i >= 0) raw.push(t.slice(Math.max(0, i - 40), i + 60).replace(/\s+/g, " "));
  }
  const arith = [...document.querySelectorAll(".arithmatex")];
  return {
    title: document.title,
    status_text: document.body ? document.body.innerText.slice(0, 200) : "",
    mathjax_loaded: mathjaxLoaded,
    mathjax_version: mathjaxLoaded ? mj.version : null,
    maths_rendered: document.querySelectorAll("mjx-container").length,
    arithmatex: arith.length,
    arithmatex_unrendered: arith.filter((e) => !e.querySelector("mjx-container"))
      .map((e) => e.textContent.trim().slice(0, 80)),
    maths_errors: [...document.querySelectorAll("mjx-merror, [data-mjx-error]")]
      .map((e) => (e.getAttribute("data-mjx-error") || e.textContent).slice(0, 120)),
    raw_maths: raw,
    images: document.images.length,
    broken_images: [...document.images].filter((i) => !i.complete || i.naturalWidth === 0)
      .map((i) => i.currentSrc || i.src),
    height: Math.ceil(document.documentElement.scrollHeight),
  };
})()
"""


class CheckError(Exception):
    """The check could not run."""


# ------------------------------------------------------------------------------ static scan

_TAG = re.compile(r"<(script|link)\b([^>]*)>", re.IGNORECASE)
_ATTR = re.compile(r"""\b(src|href|rel)\s*=\s*("([^"]*)"|'([^']*)'|([^\s>]+))""", re.IGNORECASE)


def external_assets(site: Path) -> list[str]:
    """``file: <tag>`` for each script or link in the built HTML that points off the site."""
    bad = []
    for page in sorted(site.rglob("*.html")):
        for tag in _TAG.finditer(page.read_text(encoding="utf-8", errors="replace")):
            attrs = {
                m.group(1).lower(): next(g for g in m.groups()[2:] if g is not None)
                for m in _ATTR.finditer(tag.group(2))
            }
            url = attrs.get("src" if tag.group(1).lower() == "script" else "href", "")
            rel = attrs.get("rel", "").lower()
            if tag.group(1).lower() == "link" and rel in ("canonical", "alternate"):
                continue
            if urlsplit(url).scheme in ("http", "https") or url.startswith("//"):
                bad.append(f"{page.relative_to(site)}: {tag.group(0)[:160]}")
    return bad


# ----------------------------------------------------------------------------------- server


class _Handler(SimpleHTTPRequestHandler):
    log: ClassVar[list] = []  # (path, status, referer path) of each request; one list per server

    def log_message(self, format, *args):
        pass

    def list_directory(self, path):
        # A folder without index.html is a missing page, not a listing.
        self.send_error(404, "No index.html here")
        return None

    def log_request(self, code="-", size="-"):
        referer = urlsplit(self.headers.get("Referer", "")).path if self.headers else ""
        self.log.append((self.path, int(getattr(code, "value", code)), referer))


def serve(site: Path) -> tuple[ThreadingHTTPServer, list]:
    log: list = []
    handler = type("Handler", (_Handler,), {"log": log})
    server = ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(handler, directory=site))
    server.daemon_threads = True
    return server, log


# --------------------------------------------------------------------------------- Chromium


def find_chromium(explicit: str | None) -> str:
    for name in (explicit, os.environ.get("CHROMIUM"), "chromium", "chromium-browser"):
        if name and (path := shutil.which(name)):
            return path
    if path := shutil.which("google-chrome"):
        return path
    raise CheckError(
        "docs check: Chromium not found (looked for --chromium, $CHROMIUM, chromium, "
        "chromium-browser, google-chrome); `bash scripts/setup.sh docs` installs Debian's "
        "(apt-get install -y chromium)"
    )


class Browser:
    """Chromium started headless, spoken to over ``--remote-debugging-pipe``."""

    def __init__(self, binary: str, log_path: Path):
        self.profile = tempfile.mkdtemp(prefix="docs-check-chromium-")
        # Our ends of the two pipes, moved to high descriptors so that mapping the other
        # ends onto the child's 3 (commands in) and 4 (messages out) cannot collide.
        cmd_r, cmd_w = os.pipe()
        msg_r, msg_w = os.pipe()
        high = [fcntl.fcntl(fd, fcntl.F_DUPFD_CLOEXEC, 64) for fd in (cmd_r, msg_w)]
        for fd in (cmd_r, msg_w):
            os.close(fd)
        argv = [binary, *CHROMIUM_FLAGS, f"--user-data-dir={self.profile}", "about:blank"]
        self.pid = os.posix_spawn(
            binary,
            argv,
            os.environ,
            file_actions=[
                (os.POSIX_SPAWN_OPEN, 0, os.devnull, os.O_RDONLY, 0),
                (
                    os.POSIX_SPAWN_OPEN,
                    1,
                    str(log_path),
                    os.O_WRONLY | os.O_CREAT | os.O_TRUNC,
                    0o644,
                ),
                (os.POSIX_SPAWN_DUP2, 1, 2),
                (os.POSIX_SPAWN_DUP2, high[0], 3),
                (os.POSIX_SPAWN_DUP2, high[1], 4),
            ],
            setpgroup=0,
        )
        for fd in high:
            os.close(fd)
        self.out, self.inp = cmd_w, msg_r
        self.next_id = 0
        self.pending: dict[int, queue.Queue] = {}
        self.events: dict[str | None, queue.Queue] = {}
        self.lock = threading.Lock()
        self.write_lock = threading.Lock()  # pages are checked from several threads
        self.closed = False
        self.log_path = log_path
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self):
        buf = b""
        while chunk := os.read(self.inp, 1 << 16):
            buf += chunk
            *messages, buf = buf.split(b"\0")
            for raw in messages:
                msg = json.loads(raw)
                if "id" in msg:
                    with self.lock:
                        box = self.pending.pop(msg["id"], None)
                    if box is not None:
                        box.put(msg)
                else:
                    with self.lock:
                        box = self.events.setdefault(msg.get("sessionId"), queue.Queue())
                    box.put(msg)
        with self.lock:
            self.closed = True
            for box in self.pending.values():
                box.put({"error": {"message": "Chromium closed its DevTools pipe"}})

    def send(
        self,
        method: str,
        params: dict | None = None,
        session: str | None = None,
        timeout: float = 60.0,
    ) -> dict:
        with self.lock:
            if self.closed:
                raise CheckError(f"docs check: Chromium has exited ({method}){self._log_tail()}")
            self.next_id += 1
            ident = self.next_id
            box = self.pending[ident] = queue.Queue()
        msg = {"id": ident, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        try:
            with self.write_lock:
                os.write(self.out, json.dumps(msg).encode() + b"\0")
        except OSError as exc:
            raise CheckError(f"docs check: Chromium: {method}: {exc}{self._log_tail()}") from None
        try:
            reply = box.get(timeout=timeout)
        except queue.Empty:
            msg = f"docs check: no answer from Chromium to {method} in {timeout:.0f} s"
            raise CheckError(msg) from None
        if "error" in reply:
            message = reply["error"].get("message")
            raise CheckError(f"docs check: Chromium: {method}: {message}{self._log_tail()}")
        return reply.get("result", {})

    def _log_tail(self) -> str:
        if not self.closed:
            return ""
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()[-10:]
        except OSError:
            return ""
        return "\nChromium's last lines:\n" + "\n".join(lines)

    def session_events(self, session: str) -> queue.Queue:
        with self.lock:
            return self.events.setdefault(session, queue.Queue())

    def close(self):
        try:
            self.send("Browser.close", timeout=10)
        except CheckError:
            pass
        deadline, exited = time.monotonic() + 10, False
        while not exited and time.monotonic() < deadline:
            exited = os.waitpid(self.pid, os.WNOHANG) != (0, 0)
            time.sleep(0 if exited else 0.1)
        try:
            # Chromium's helper processes share its process group; end any left behind.
            os.killpg(self.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        if not exited:
            os.waitpid(self.pid, 0)
        for fd in (self.out, self.inp):
            try:
                os.close(fd)
            except OSError:
                pass
        shutil.rmtree(self.profile, ignore_errors=True)


# ------------------------------------------------------------------------------- page check


def server_error_log(server_log: list) -> list[tuple[str, int, str]]:
    """The server's 4xx and 5xx answers so far: (path, status, referer path)."""
    return [entry for entry in list(server_log) if entry[1] >= 400]


def check_page(
    browser: Browser, base: str, path: str, needs_maths: bool, shot: Path, server_log: list
) -> dict:
    url = base + path
    origin = urlsplit(base).netloc
    target = browser.send("Target.createTarget", {"url": "about:blank"})["targetId"]
    session = browser.send("Target.attachToTarget", {"targetId": target, "flatten": True})[
        "sessionId"
    ]
    events = browser.session_events(session)
    for method, params in (
        ("Page.enable", {}),
        ("Runtime.enable", {}),
        ("Log.enable", {}),
        ("Network.enable", {}),
        ("Network.setCacheDisabled", {"cacheDisabled": True}),
        (
            "Emulation.setDeviceMetricsOverride",
            {"width": WIDTH, "height": HEIGHT, "deviceScaleFactor": 1, "mobile": False},
        ),
    ):
        browser.send(method, params, session)
    start = time.monotonic()
    problems: list[str] = []
    nav = browser.send("Page.navigate", {"url": url}, session)
    if nav.get("errorText"):
        problems.append(f"navigation failed: {nav['errorText']}")

    seen: list[dict] = []

    def drain(until_load: bool, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            try:
                msg = events.get(timeout=max(0.0, left)) if left > 0 else events.get_nowait()
            except queue.Empty:
                return False
            seen.append(msg)
            if until_load and msg.get("method") == "Page.loadEventFired":
                return True

    if not nav.get("errorText") and not drain(True, 30):
        problems.append("no load event within 30 s")
    probe = browser.send(
        "Runtime.evaluate",
        {"expression": PAGE_PROBE, "awaitPromise": True, "returnByValue": True},
        session,
        timeout=90,
    )
    if "exceptionDetails" in probe:
        problems.append(f"page probe failed: {probe['exceptionDetails'].get('text')}")
        info = {}
    else:
        info = probe["result"]["value"]
    height = min(max(int(info.get("height") or HEIGHT), HEIGHT), MAX_SHOT_HEIGHT)
    image = browser.send(
        "Page.captureScreenshot",
        {
            "format": "png",
            "captureBeyondViewport": True,
            "clip": {"x": 0, "y": 0, "width": WIDTH, "height": height, "scale": 1},
        },
        session,
    )
    shot.write_bytes(base64.b64decode(image["data"]))
    drain(False, 0.5)
    browser.send("Target.closeTarget", {"targetId": target})

    urls = {}
    for msg in seen:
        method, params = msg.get("method"), msg.get("params", {})
        if method == "Runtime.exceptionThrown":
            d = params["exceptionDetails"]
            text = d.get("exception", {}).get("description") or d.get("text")
            problems.append(f"uncaught exception: {text[:300]}")
        elif method == "Runtime.consoleAPICalled" and params.get("type") in ("error", "assert"):
            args = " ".join(str(a.get("value", a.get("description", ""))) for a in params["args"])
            problems.append(f"console.{params['type']}: {args[:300]}")
        elif method == "Log.entryAdded" and params["entry"]["level"] == "error":
            e = params["entry"]
            problems.append(f"console error ({e['source']}): {e['text'][:200]} {e.get('url', '')}")
        elif method == "Network.requestWillBeSent":
            urls[params["requestId"]] = params["request"]["url"]
            req = urlsplit(params["request"]["url"])
            if req.scheme in ("http", "https", "ws", "wss") and req.netloc != origin:
                problems.append(f"request off the site: {params['request']['url']}")
        elif method == "Network.responseReceived":
            r = params["response"]
            if r["status"] >= 400:
                problems.append(f"HTTP {r['status']}: {r['url']}")
        elif method == "Network.loadingFailed" and not params.get("canceled"):
            what = urls.get(params["requestId"], params.get("type"))
            problems.append(f"request failed ({params.get('errorText')}): {what}")
    # The server's own log catches what the browser's events might miss: an error for this
    # page or for a file it asked for (its Referer); one already reported is not repeated.
    reported = " ".join(problems)
    for req, code, referer in server_error_log(server_log):
        if f"/{path}" in (req, referer) and f"{origin}{req}" not in reported:
            problems.append(f"server answered {code} for {req}")

    if info:
        if info["broken_images"]:
            problems.append(f"broken images: {info['broken_images']}")
        if info["arithmatex_unrendered"]:
            n = len(info["arithmatex_unrendered"])
            problems.append(
                f"{n} maths element(s) not rendered, e.g. {info['arithmatex_unrendered'][0]!r}"
            )
        if info["raw_maths"]:
            problems.append(f"raw TeX in the text: {info['raw_maths']}")
        if info["maths_errors"]:
            problems.append(f"MathJax errors: {info['maths_errors'][:5]}")
        if needs_maths and not info["maths_rendered"]:
            problems.append(
                "no rendered maths (mjx-container) on a page with equations"
                + ("" if info["mathjax_loaded"] else "; MathJax did not load")
            )
    # One failure can show up as several events (a 404 is a network event, a console error
    # and a server log line); keep each message once, in order.
    problems = list(dict.fromkeys(problems))
    return {
        "page": path or "/",
        "url": url,
        "ok": not problems,
        "problems": problems,
        "title": info.get("title"),
        "maths_rendered": info.get("maths_rendered"),
        "mathjax_version": info.get("mathjax_version"),
        "images": info.get("images"),
        "screenshot": str(shot),
        "seconds": round(time.monotonic() - start, 2),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "pages",
        nargs="*",
        default=list(DEFAULT_PAGES),
        help="paths under the site, each optionally with '=maths' (default: %(default)s)",
    )
    ap.add_argument("--site", type=Path, default=Path("site"), help="the built site")
    ap.add_argument(
        "--out", type=Path, default=Path("outputs/docs_check"), help="screenshots and report.json"
    )
    ap.add_argument("--chromium", help="the Chromium binary")
    ap.add_argument(
        "--all", action="store_true", help="also every other page of the site, after PAGE ..."
    )
    ap.add_argument(
        "--jobs", type=int, default=3, help="pages open at once, each in its own tab (default 3)"
    )
    args = ap.parse_args(argv)
    if args.jobs < 1:
        ap.error(f"--jobs must be at least 1, got {args.jobs}")
    t0 = time.monotonic()
    try:
        if not (args.site / "index.html").is_file():
            raise CheckError(f"docs check: no built site at {args.site} (run mkdocs build)")
        binary = find_chromium(args.chromium)
        pages = list(args.pages)
        if args.all:
            named = {spec.partition("=")[0].strip("/") for spec in pages}
            for index in sorted(args.site.rglob("index.html")):
                path = index.parent.relative_to(args.site).as_posix().strip(".")
                if path.strip("/") not in named:
                    pages.append(f"{path}/" if path else "")
        args.out.mkdir(parents=True, exist_ok=True)
        external = external_assets(args.site)
        server, server_log = serve(args.site.resolve())
        browser = Browser(binary, args.out / "chromium.log")
        threading.Thread(target=server.serve_forever, daemon=True).start()
        base = f"http://127.0.0.1:{server.server_address[1]}/"
        try:
            version = browser.send("Browser.getVersion")["product"]

            def check(spec: str) -> dict:
                path, _, flag = spec.partition("=")
                path = path.lstrip("/")
                slug = re.sub(r"[^\w.-]+", "_", path.strip("/")) or "index"
                shot = args.out / f"{slug}.png"
                return check_page(browser, base, path, flag == "maths", shot, server_log)

            with ThreadPoolExecutor(args.jobs) as pool:
                reports = list(pool.map(check, pages))  # in the order of `pages`
            # An error the server answered that no page's report names (e.g. a font that a
            # stylesheet asked for) fails the check on its own.
            named = " ".join(p for r in reports for p in r["problems"])
            stray = [
                f"server answered {code} for {req} (asked for by {referer or 'no page'})"
                for req, code, referer in server_error_log(server_log)
                if req not in named
            ]
        finally:
            browser.close()
            server.shutdown()
            server.server_close()
    except CheckError as exc:
        print(exc, file=sys.stderr)
        return 2
    ok = not external and not stray and all(r["ok"] for r in reports)
    report = {
        "ok": ok,
        "browser": version,
        "site": str(args.site),
        "external_assets": external,
        "server_errors": stray,
        "pages": reports,
        "seconds": round(time.monotonic() - t0, 2),
    }
    (args.out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    print(f"docs check: {version}, site {args.site}, screenshots in {args.out}/")
    if external:
        print(f"  FAIL  {len(external)} script/link tag(s) point off the site:")
        for line in external[:20]:
            print(f"        {line}")
    if stray:
        print(f"  FAIL  {len(stray)} server error(s) that no page reported:")
        for line in stray[:20]:
            print(f"        {line}")
    for r in reports:
        extra = f", {r['maths_rendered']} maths rendered" if r["maths_rendered"] else ""
        print(
            f"  {'ok  ' if r['ok'] else 'FAIL'}  /{r['page'].lstrip('/')} "
            f"({r['title']!r}, {r['images']} images{extra}, {r['seconds']} s)"
        )
        for p in r["problems"][:20]:
            print(f"        {p}")
    failed = sum(not r["ok"] for r in reports) + bool(external) + bool(stray)
    verdict = "all checks pass" if ok else f"{failed} of {len(reports) + 2} checks FAIL"
    print(f"docs check: {verdict} ({report['seconds']} s)")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
