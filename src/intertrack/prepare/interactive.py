"""``intertrack prepare ... --interactive``: a page served on 127.0.0.1 that shows each frame with
its person (red) and object (green) masks, takes positive and negative clicks, and reruns the
preparation with them.

A submitted frame's clicks become ``--click FRAME:x,y[,+|-]`` hints and go through
:func:`intertrack.prepare.run.prepare_video` exactly as on the command line: they constrain the
keyframe's segmentation (a frame with a box) or correct the mask propagated there, and the run
resumes at that frame (the frames before it are kept). The page then shows the new masks. "Done"
ends the server; :attr:`PrepareServer.click_flags` are the flags that repeat the result headless.

Everything the page needs is inline in its HTML (no external assets). Endpoints:

- ``GET /``: the page;
- ``GET /api/state``: frames, size, clicks per frame, boxes, flagged frames, frames without a person,
  ``version`` (counts the reruns) and the equivalent ``--click`` flags;
- ``GET /api/frame/N.png``: frame N with its masks overlaid (full size);
- ``GET /api/frame/N.json``: frame N's mask areas and boxes, its flag and its clicks;
- ``POST /api/clicks`` ``{"frame": N, "clicks": [[x, y, "+" or "-"], ...]}``: the frame's clicks
  (replacing those it had; ``[]`` removes them), in pixels of the full-size video; the answer is
  the new state, or ``{"error": ...}`` (400: a malformed request; 404: no such frame; 422: the
  preparation refused the clicks, which are then dropped again);
- ``POST /api/done``: ends the server.
"""

from __future__ import annotations

import errno
import io
import json
import logging
import re
import threading
import time
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np

from intertrack.errors import UserError

__all__ = ["PAGE", "PrepareServer"]

log = logging.getLogger(__name__)
MAX_BODY = 1 << 20
DISCARD_LIMIT = 64 << 20  # a refused body up to this size is read before the 413 is sent


class _Problem(Exception):
    def __init__(self, status: HTTPStatus, message: str):
        super().__init__(message)
        self.status = status


def _mask_box(m: np.ndarray) -> list[int] | None:
    ys, xs = np.nonzero(m)
    if not len(xs):
        return None
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)]


class PrepareServer:
    """The preparation of ``video`` into ``out`` with ``prepare_kwargs`` (those of
    :func:`~intertrack.prepare.run.prepare_video` but ``click``), served for clicks at
    :attr:`url`. The constructor binds the port (0: a free one; a port in use is a
    :class:`~intertrack.errors.UserError`), :meth:`prepare` runs the preparation with the clicks
    so far, :meth:`serve` answers requests until "done" (or :meth:`shutdown`)."""

    def __init__(self, video, out, *, click: tuple[str, ...] = (), port: int = 0, host: str = "127.0.0.1",
                 **prepare_kwargs):  # fmt: skip
        self.video, self.out = video, Path(out)
        self.kwargs = prepare_kwargs
        self.initial_clicks = tuple(click)
        self.clicks: dict[int, list[tuple[int, int, bool]]] = {}
        self.result = None
        self.version = 0
        self.meta: dict = {}
        self.lock = threading.Lock()
        self.done = threading.Event()
        try:
            self.httpd = ThreadingHTTPServer((host, port), self._handler())
        except OSError as e:
            if e.errno == errno.EADDRINUSE:
                raise UserError(f"--port {port}: port {port} on {host} is in use; give another one, or --port 0 "
                                "for a free one") from None  # fmt: skip
            raise UserError(f"--port {port}: cannot serve on {host}:{port} ({e.strerror or e})") from None
        self.httpd.daemon_threads = True
        self.url = f"http://{host}:{self.httpd.server_address[1]}/"

    # ------------------------------------------------------------------ the preparation

    def click_strings(self, clicks: dict[int, list[tuple[int, int, bool]]] | None = None) -> tuple[str, ...]:
        clicks = self.clicks if clicks is None else clicks
        return tuple(f"{f}:{x},{y}" + ("" if p else ",-") for f in sorted(clicks) for x, y, p in clicks[f])

    @property
    def click_flags(self) -> str:
        """The ``--click`` flags that give the current masks headless."""
        return " ".join(f"--click {c}" for c in self.click_strings())

    def prepare(self):
        """Run (or resume) the preparation with the current clicks; returns its
        :class:`~intertrack.prepare.run.PrepareResult`."""
        from intertrack.prepare.hints import parse_click
        from intertrack.prepare.run import prepare_video

        first = self.result is None
        r = prepare_video(self.video, self.out, click=self.initial_clicks if first else self.click_strings(), **self.kwargs)
        self.result = r
        self.meta = json.loads((self.out / "sequence.json").read_text())
        if first:  # the command line's clicks, as the page shows and edits them
            for c in self.initial_clicks:
                f, x, y, p = parse_click(c, self.meta["width"], self.meta["height"])
                self.clicks.setdefault(f, []).append((x, y, p))
        self.version += 1
        return r

    def set_clicks(self, frame: int, clicks: list[tuple[int, int, bool]]) -> float:
        """Replace ``frame``'s clicks and rerun; on a :class:`UserError` the clicks before are
        restored (the run resumes where it stopped) and the error raised. Returns the seconds."""
        old = {k: list(v) for k, v in self.clicks.items()}
        if clicks:
            self.clicks[frame] = list(clicks)
        else:
            self.clicks.pop(frame, None)
        t0 = time.perf_counter()
        try:
            self.prepare()
        except UserError:
            self.clicks = old
            self.prepare()
            raise
        return time.perf_counter() - t0

    def state(self) -> dict:
        m, info = self.meta, self.meta.get("prepare", {})
        hints = info.get("hints", {})
        return {"frames": m["num_frames"], "width": m["width"], "height": m["height"], "version": self.version,
                "clicks": {str(f): [[x, y, "+" if p else "-"] for x, y, p in cl] for f, cl in sorted(self.clicks.items())},
                "boxes": {k: v["box"] for k, v in hints.items() if "box" in v},
                "flagged": info.get("qc_failed", {}), "person_missing": info.get("person_missing", []),
                "resumed_from": self.result.resumed_from if self.result else None,
                "click_flags": self.click_flags, "done": self.done.is_set()}  # fmt: skip

    # ------------------------------------------------------------------ serving

    def serve(self) -> None:
        """Answer requests until "done" (or :meth:`shutdown`); the port is closed after."""
        try:
            self.httpd.serve_forever(poll_interval=0.2)
        finally:
            self.httpd.server_close()

    def shutdown(self) -> None:
        self.done.set()
        threading.Thread(target=self.httpd.shutdown, daemon=True).start()

    def _frame_index(self, text: str) -> int:
        n = self.meta["num_frames"]
        i = int(text)
        if not 0 <= i < n:
            raise _Problem(HTTPStatus.NOT_FOUND, f"frame {i}: the clip has {n} frames (0-{n - 1})")
        return i

    def _frame_files(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        from intertrack.data.files import read_mask, read_rgb

        d = self.out / "frames" / f"{i:06d}"
        return read_rgb(d / "rgb.png"), read_mask(d / "human_mask.png"), read_mask(d / "object_mask.png")

    def frame_png(self, i: int) -> bytes:
        from PIL import Image

        from intertrack.synth.preview import overlay

        rgb, human, obj = self._frame_files(i)
        buf = io.BytesIO()
        Image.fromarray(overlay(rgb, human, obj, obj)).save(buf, format="PNG", compress_level=1)
        return buf.getvalue()

    def frame_json(self, i: int) -> dict:
        _, human, obj = self._frame_files(i)
        return {"frame": i, "object_area": int(obj.sum()), "object_box": _mask_box(obj), "person_area": int(human.sum()),
                "person_box": _mask_box(human), "flag": self.state()["flagged"].get(str(i), ""),
                "clicks": [[x, y, "+" if p else "-"] for x, y, p in self.clicks.get(i, [])], "version": self.version}  # fmt: skip

    def parse_clicks(self, body: bytes) -> tuple[int, list[tuple[int, int, bool]]]:
        """(frame, clicks) from a ``POST /api/clicks`` body; :class:`_Problem` when malformed."""
        from intertrack.prepare.hints import parse_click

        usage = 'expected {"frame": N, "clicks": [[x, y, "+" or "-"], ...]} (pixels of the full-size video)'
        try:
            d = json.loads(body.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise _Problem(HTTPStatus.BAD_REQUEST, f"the request is not JSON ({e}); {usage}") from None
        if not isinstance(d, dict) or not isinstance(d.get("frame"), int) or isinstance(d["frame"], bool) \
                or not isinstance(d.get("clicks"), list):  # fmt: skip
            raise _Problem(HTTPStatus.BAD_REQUEST, usage)
        frame = self._frame_index(str(d["frame"]))
        out = []
        for c in d["clicks"]:
            ok = isinstance(c, list) and len(c) in (2, 3) and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                                 for v in c[:2])  # fmt: skip
            if not ok or (len(c) == 3 and c[2] not in ("+", "-")):
                raise _Problem(HTTPStatus.BAD_REQUEST, f"click {json.dumps(c)}: {usage}")
            sign = c[2] if len(c) == 3 else "+"
            try:
                _, x, y, p = parse_click(f"{frame}:{c[0]},{c[1]},{sign}", self.meta["width"], self.meta["height"])
            except UserError as e:
                raise _Problem(HTTPStatus.BAD_REQUEST, str(e).replace("--click ", "click ", 1)) from None
            out.append((x, y, p))
        return frame, out

    def _handler(self):
        app = self

        class Handler(BaseHTTPRequestHandler):
            server_version = "intertrack-prepare"

            def log_message(self, fmt, *args):
                log.debug("%s " + fmt, self.address_string(), *args)

            def _send(self, status: HTTPStatus, body: bytes, ctype: str) -> None:
                self.send_response(status)
                self.send_header("Content-Type", ctype)
                self.send_header("Content-Length", str(len(body)))
                self.send_header("Cache-Control", "no-store")
                self.end_headers()
                self.wfile.write(body)

            def _discard(self, n: int) -> None:
                """Read and drop up to DISCARD_LIMIT bytes of a refused body; past that, close the connection."""
                left = min(n, DISCARD_LIMIT)
                while left > 0:
                    chunk = self.rfile.read(min(left, 1 << 16))
                    if not chunk:
                        break
                    left -= len(chunk)
                if n > DISCARD_LIMIT:
                    self.close_connection = True

            def _json(self, obj: dict, status: HTTPStatus = HTTPStatus.OK) -> None:
                self._send(status, json.dumps(obj).encode(), "application/json")

            def _route(self, method: str) -> None:
                path = self.path.split("?", 1)[0]
                try:
                    if method == "GET" and path in ("/", "/index.html"):
                        return self._send(HTTPStatus.OK, PAGE.encode(), "text/html; charset=utf-8")
                    if method == "GET" and path == "/api/state":
                        with app.lock:
                            return self._json(app.state())
                    m = re.fullmatch(r"/api/frame/(-?\d+)\.(png|json)", path)
                    if method == "GET" and m:
                        with app.lock:
                            i = app._frame_index(m.group(1))
                            if m.group(2) == "png":
                                return self._send(HTTPStatus.OK, app.frame_png(i), "image/png")
                            return self._json(app.frame_json(i))
                    if method == "POST" and path in ("/api/clicks", "/api/done"):
                        n = int(self.headers.get("Content-Length") or 0)
                        if n > MAX_BODY:
                            self._discard(n)  # read it first: a client still sending gets the 413, not a broken pipe
                            raise _Problem(HTTPStatus.REQUEST_ENTITY_TOO_LARGE, f"request of {n} bytes (at most {MAX_BODY})")
                        body = self.rfile.read(n)
                        if path == "/api/done":
                            self._json({"done": True, "click_flags": app.click_flags})
                            return app.shutdown()
                        with app.lock:
                            if app.done.is_set():
                                raise _Problem(HTTPStatus.CONFLICT, "done: the server is closing")
                            frame, clicks = app.parse_clicks(body)
                            try:
                                secs = app.set_clicks(frame, clicks)
                            except UserError as e:
                                raise _Problem(HTTPStatus.UNPROCESSABLE_ENTITY, str(e)) from None
                            return self._json({**app.state(), "seconds": round(secs, 2)})
                    if path.startswith("/api/") or path in ("/", "/index.html"):
                        raise _Problem(HTTPStatus.METHOD_NOT_ALLOWED if method == "POST" or path == "/api/done"
                                       else HTTPStatus.NOT_FOUND, f"{method} {path}: not an endpoint")  # fmt: skip
                    raise _Problem(HTTPStatus.NOT_FOUND, f"{path}: not found")
                except _Problem as e:
                    self._json({"error": str(e)}, e.status)
                except ConnectionError:  # the browser gave up on the answer (a picture it no longer shows)
                    pass
                except Exception as e:  # a bug: say so on the page, keep serving
                    log.exception("interactive page: %s %s", method, path)
                    self._json({"error": f"internal error: {type(e).__name__}: {e}"}, HTTPStatus.INTERNAL_SERVER_ERROR)

            def do_GET(self):
                self._route("GET")

            def do_POST(self):
                self._route("POST")

        return Handler


PAGE = r"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>intertrack prepare</title>
<style>
body{font:14px system-ui,sans-serif;margin:10px;background:#222;color:#eee}
button,input{font:inherit}
#bar>*{margin-right:6px;vertical-align:middle}
#wrap{position:relative;display:inline-block;margin-top:8px;cursor:crosshair;line-height:0}
#img{display:block;user-select:none;image-rendering:pixelated}
#dots{position:absolute;left:0;top:0;width:100%;height:100%;pointer-events:none}
#status{margin-top:6px;min-height:1.4em;line-height:1.4em}
.error{color:#ff8080}.flagged{color:#ffa040}
#flaggedlist button{padding:0 4px;margin:1px}
</style></head><body data-status="loading">
<div id="bar">
<button id="prev" title="previous frame (left arrow)">&#9664;</button>
<input id="slider" type="range" min="0" max="0" value="0" style="width:30vw">
<button id="next" title="next frame (right arrow)">&#9654;</button>
frame <input id="frameno" type="number" min="0" value="0" style="width:5em"> of <span id="nframes">?</span>
<label title="or shift-click for a negative point (key n toggles)"><input id="negative" type="checkbox"> negative (&minus;)</label>
<button id="apply">apply clicks</button>
<button id="clear" title="remove this frame's clicks and rerun">clear clicks</button>
<button id="done">done</button>
</div>
<div>person <span style="color:#ff5050">red</span>, object <span style="color:#50ff50">green</span> (outlined blue), box
<span style="color:#ffff00">yellow</span>;
click on the object (+) or shift-click on what is wrongly in its mask (&minus;), then apply.
<span id="flaggedlist"></span></div>
<div id="wrap"><img id="img" alt="frame" draggable="false"><svg id="dots"></svg></div>
<div id="status">loading&hellip;</div>
<div id="flags" style="font-family:monospace;opacity:.8"></div>
<script>
"use strict";
let S = null, cur = 0, pending = {}, busy = false;
const $ = id => document.getElementById(id);
function setStatus(text, kind) {
  $("status").textContent = text; $("status").className = kind === "error" ? "error" : "";
  document.body.dataset.status = kind;
}
async function api(path, body) {
  const r = await fetch(path, body === undefined ? {} : {method: "POST", headers: {"Content-Type": "application/json"},
                                                        body: JSON.stringify(body)});
  const d = await r.json();
  if (!r.ok) throw new Error(d.error || r.statusText);
  return d;
}
function clicksOf(i) { return ((S && S.clicks[String(i)]) || []).concat(pending[i] || []); }
function drawDots() {
  const svg = $("dots"), img = $("img");
  svg.setAttribute("viewBox", "0 0 " + S.width + " " + S.height);
  svg.setAttribute("preserveAspectRatio", "none");
  const r = Math.max(3, S.width / 160);
  const put = (c, isPending) => {
    const pos = c[2] !== "-";
    const e = document.createElementNS("http://www.w3.org/2000/svg", "circle");
    e.setAttribute("cx", c[0] + 0.5); e.setAttribute("cy", c[1] + 0.5); e.setAttribute("r", r);
    e.setAttribute("fill", isPending ? "none" : (pos ? "#00e0ff" : "#ff30ff"));
    e.setAttribute("stroke", pos ? "#00e0ff" : "#ff30ff"); e.setAttribute("stroke-width", r / 2);
    e.setAttribute("class", (pos ? "pos" : "neg") + (isPending ? " pending" : " applied"));
    svg.appendChild(e);
  };
  svg.innerHTML = "";
  const bx = S.boxes[String(cur)];
  if (bx) {
    const e = document.createElementNS("http://www.w3.org/2000/svg", "rect");
    e.setAttribute("x", bx[0]); e.setAttribute("y", bx[1]); e.setAttribute("width", bx[2]); e.setAttribute("height", bx[3]);
    e.setAttribute("fill", "none"); e.setAttribute("stroke", "#ffff00"); e.setAttribute("stroke-width", r / 3);
    e.setAttribute("class", "box"); svg.appendChild(e);
  }
  ((S.clicks[String(cur)]) || []).forEach(c => put(c, false));
  (pending[cur] || []).forEach(c => put(c, true));
}
function show(i) {
  if (!S) return;
  cur = Math.max(0, Math.min(S.frames - 1, i));
  $("slider").value = cur; $("frameno").value = cur;
  const img = $("img");
  img.dataset.frame = cur; img.dataset.version = S.version;
  img.src = "/api/frame/" + cur + ".png?v=" + S.version;
  drawDots();
  const f = S.flagged[String(cur)];
  if (!busy) setStatus("frame " + cur + (f ? " (check: " + f + ")" : "") +
                       ((pending[cur] || []).length ? ", " + pending[cur].length + " click(s) to apply" : ""), "ready");
}
function fit() {
  if (!S) return;
  const k = Math.min(0.96 * window.innerWidth / S.width, 0.78 * window.innerHeight / S.height);
  $("img").style.width = Math.round(S.width * k) + "px";
}
window.addEventListener("resize", fit);
function refresh(state) {
  S = state; fit();
  $("slider").max = S.frames - 1; $("frameno").max = S.frames - 1; $("nframes").textContent = S.frames;
  const fl = $("flaggedlist"); fl.innerHTML = "";
  const keys = Object.keys(S.flagged).map(Number).sort((a, b) => a - b);
  if (keys.length) {
    const t = document.createElement("span"); t.className = "flagged";
    t.textContent = " frames that failed a check: "; fl.appendChild(t);
    keys.slice(0, 40).forEach(k => { const b = document.createElement("button"); b.textContent = k;
                                     b.title = S.flagged[String(k)]; b.onclick = () => show(k); fl.appendChild(b); });
  }
  $("flags").textContent = S.click_flags ? "headless: " + S.click_flags : "";
  show(cur);
}
$("img").addEventListener("load", () => { $("img").dataset.loaded = $("img").dataset.version + ":" + $("img").dataset.frame; });
$("wrap").addEventListener("click", ev => {
  if (!S || busy) return;
  const b = $("img").getBoundingClientRect();
  const x = Math.floor((ev.clientX - b.left) * S.width / b.width), y = Math.floor((ev.clientY - b.top) * S.height / b.height);
  if (x < 0 || y < 0 || x >= S.width || y >= S.height) return;
  const neg = ev.shiftKey || $("negative").checked;
  (pending[cur] = pending[cur] || []).push([x, y, neg ? "-" : "+"]);
  show(cur);
});
async function submit(clicks) {
  if (busy) return;
  busy = true; setStatus("rerunning from frame " + cur + " with " + clicks.length + " click(s)...", "working");
  try {
    const d = await api("/api/clicks", {frame: cur, clicks: clicks});
    delete pending[cur]; busy = false; refresh(d);
    setStatus("frame " + cur + ": new masks (rerun from frame " + d.resumed_from + " in " + d.seconds + " s)", "ready");
  } catch (e) { busy = false; setStatus(e.message, "error"); }
}
$("apply").onclick = () => submit(clicksOf(cur));
$("clear").onclick = () => { pending[cur] = []; submit([]); };
$("done").onclick = async () => {
  try { const d = await api("/api/done", {}); setStatus("done; the command has finished, close this page. " +
                                                        (d.click_flags ? "Headless: " + d.click_flags : ""), "done"); }
  catch (e) { setStatus(e.message, "error"); }
  document.querySelectorAll("button,input").forEach(e => e.disabled = true);
};
$("prev").onclick = () => show(cur - 1);
$("next").onclick = () => show(cur + 1);
$("slider").oninput = () => show(Number($("slider").value));
$("frameno").onchange = () => show(Number($("frameno").value));
document.addEventListener("keydown", ev => {
  if (ev.target.tagName === "INPUT" && ev.target.type === "number") return;
  if (ev.key === "ArrowLeft") show(cur - 1);
  else if (ev.key === "ArrowRight") show(cur + 1);
  else if (ev.key === "n") $("negative").checked = !$("negative").checked;
});
api("/api/state").then(refresh).catch(e => setStatus(e.message, "error"));
</script></body></html>
"""
