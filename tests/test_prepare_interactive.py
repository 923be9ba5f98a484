"""`intertrack prepare --interactive`: the page's HTTP endpoints (state, frame pictures, clicks
that rerun the preparation as --click does, done) and their errors, without a browser; the CLI
with it; and the page itself in headless Chromium driven over the DevTools protocol (skipped, with
the reason, where no Chromium is installed)."""

from __future__ import annotations

import base64
import io
import json
import os
import shutil
import socket
import struct
import subprocess
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy import ndimage

from intertrack.data import read_sequence
from intertrack.prepare.interactive import PrepareServer
from intertrack.prepare.run import PrepareConfig

pytest.importorskip("cv2")
from test_prepare import FakeSegmenter, _clip, _iou

# the clip of test_prepare: the object jumps at frame 4 and the flow loses it there; a click on its
# new place and a negative one on its old place fix frames 4-6 (as --click 4:143,55 --click 4:85,55,-)
FIX = [[143, 55, "+"], [85, 55, "-"]]


def _server(tmp_path, **kw) -> tuple[PrepareServer, list[np.ndarray], threading.Thread]:
    gts = _clip(tmp_path / "c", n=7, jump_at=4)
    srv = PrepareServer(tmp_path / "c", tmp_path / "s", box="66,36,38,38", segmenter=FakeSegmenter(), progress=False,
                        config=PrepareConfig(qc="warn"), **kw)  # fmt: skip
    srv.prepare()
    t = threading.Thread(target=srv.serve, daemon=True)
    t.start()
    return srv, gts, t


def _get(url: str) -> tuple[int, bytes, str]:
    try:
        with urllib.request.urlopen(url, timeout=30) as r:
            return r.status, r.read(), r.headers["Content-Type"]
    except urllib.error.HTTPError as e:
        return e.code, e.read(), e.headers["Content-Type"]


def _post(url: str, body) -> tuple[int, dict]:
    data = body if isinstance(body, bytes) else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, method="POST", headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=60) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


def _object_iou(seq: Path, i: int, gt: np.ndarray) -> float:
    return _iou(read_sequence(seq, validate=False).frame(i).object_mask, gt)


def test_endpoints_and_a_click_round_trip(tmp_path):
    srv, gts, t = _server(tmp_path)
    u = srv.url
    assert u.startswith("http://127.0.0.1:") and not u.endswith(":0/")
    code, page, ctype = _get(u)
    assert code == 200 and ctype.startswith("text/html")
    assert b"<script" in page and b"http://" not in page.replace(b"http://www.w3.org/2000/svg", b"")  # nothing external
    code, body, _ = _get(u + "api/state")
    st = json.loads(body)
    assert code == 200 and st["frames"] == 7 and (st["width"], st["height"]) == (160, 120) and st["version"] == 1
    assert st["boxes"] == {"0": [66, 36, 38, 38]} and st["clicks"] == {} and "4" in st["flagged"]
    code, png, ctype = _get(u + "api/frame/5.png")
    im = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))
    assert code == 200 and ctype == "image/png" and im.shape == (120, 160, 3)
    rgb = np.asarray(Image.open(tmp_path / "s" / "frames" / "000005" / "rgb.png").convert("RGB"))
    obj = read_sequence(tmp_path / "s", validate=False).frame(5).object_mask
    inner = ndimage.binary_erosion(obj)  # its outline is drawn blue
    assert inner.any() and (im[inner][:, 1].astype(int) > rgb[inner][:, 1]).mean() > 0.95  # object tinted green
    assert (im[~obj & ~(im[..., 0] > rgb[..., 0])] == rgb[~obj & ~(im[..., 0] > rgb[..., 0])]).all()
    before = json.loads(_get(u + "api/frame/5.json")[1])
    assert _object_iou(tmp_path / "s", 5, gts[5]) < 0.5 and before["object_area"] > 0
    # the fix, as the page submits it: the masks of frames 4-6 follow the object again, 0-3 kept
    kept = [read_sequence(tmp_path / "s", validate=False).frame(i).object_mask for i in range(4)]
    code, st = _post(u + "api/clicks", {"frame": 4, "clicks": FIX})
    assert code == 200, st
    assert st["version"] == 2 and st["resumed_from"] == 4 and st["clicks"] == {"4": FIX} and "4" not in st["flagged"]
    assert st["click_flags"] == "--click 4:143,55 --click 4:85,55,-"
    after = json.loads(_get(u + "api/frame/5.json")[1])
    assert after["version"] == 2 and after["object_box"][0] >= 135 and after["object_box"] != before["object_box"]
    for i in range(4, 7):
        assert _object_iou(tmp_path / "s", i, gts[i]) > 0.8, i
    for i in range(4):
        assert (read_sequence(tmp_path / "s", validate=False).frame(i).object_mask == kept[i]).all()
    assert json.loads(_get(u + "api/frame/4.json")[1])["clicks"] == FIX
    assert read_sequence(tmp_path / "s").meta.extra["prepare"]["hints"]["4"] == {"clicks": [[143, 55, "+"], [85, 55, "-"]]}
    # clearing the frame's clicks takes the hint away again: the lost mask comes back
    code, st = _post(u + "api/clicks", {"frame": 4, "clicks": []})
    assert code == 200 and st["clicks"] == {} and st["resumed_from"] == 4
    assert _object_iou(tmp_path / "s", 5, gts[5]) < 0.5
    code, st = _post(u + "api/done", {})
    assert code == 200 and st["done"]
    t.join(10)
    assert not t.is_alive()
    with pytest.raises(urllib.error.URLError):
        urllib.request.urlopen(u + "api/state", timeout=5)


def test_endpoint_errors(tmp_path):
    srv, _, t = _server(tmp_path)
    u = srv.url
    try:
        for path in ("api/frame/7.png", "api/frame/7.json", "api/frame/-1.png"):
            code, body, ctype = _get(u + path)
            assert code == 404 and ctype == "application/json", path
            assert "the clip has 7 frames (0-6)" in json.loads(body)["error"], path
        assert _get(u + "api/nothing")[0] == 404 and _get(u + "favicon.ico")[0] == 404
        bad = [(b"{frame: 4", 400, "not JSON"), (b"\xff\xfe", 400, "not JSON"), ([4, FIX], 400, '{"frame": N'),
               ({"frame": "4", "clicks": FIX}, 400, '{"frame": N'), ({"frame": True, "clicks": []}, 400, '{"frame": N'),
               ({"frame": 4, "clicks": "143,55"}, 400, '{"frame": N'), ({"frame": 4, "clicks": [[143]]}, 400, "click [143]"),
               ({"frame": 4, "clicks": [[143, 55, "x"]]}, 400, "click [143, 55"), ({"frame": 4, "clicks": [["a", 5]]}, 400, "click"),
               ({"frame": 4, "clicks": [[160, 55]]}, 400, "outside the 160x120 frame"),
               ({"frame": 7, "clicks": FIX}, 404, "the clip has 7 frames"), ({"frame": -1, "clicks": FIX}, 404, "frame -1")]  # fmt: skip
        for body, status, text in bad:
            code, d = _post(u + "api/clicks", body)
            assert code == status and text in d["error"], (body, d)
        assert srv.version == 1  # nothing was rerun
        # clicks the preparation refuses (negatives over the whole keyframe box): 422 with its message,
        # and the clicks dropped again: the sequence is whole and as before
        mask0 = read_sequence(tmp_path / "s").frame(0).object_mask
        neg = [[x, y, "-"] for x in range(66, 106, 4) for y in range(36, 76, 4)]
        code, d = _post(u + "api/clicks", {"frame": 0, "clicks": neg})
        assert code == 422 and d["error"].startswith("frame 0: no object mask from --box 66,36,38,38") and "--click 0:X,Y,+" in d["error"]
        code, body, _ = _get(u + "api/state")
        assert json.loads(body)["clicks"] == {}
        assert (read_sequence(tmp_path / "s").frame(0).object_mask == mask0).all()
        big = b"{" + b" " * (2 << 20) + b"}"
        assert _post(u + "api/clicks", big)[0] == 413
        # the port is taken now: a second server on it says so, naming --port
        port = int(u.rsplit(":", 1)[1].strip("/"))
        with pytest.raises(ValueError, match=rf"--port {port}: port {port} on 127.0.0.1 is in use.*--port 0"):
            PrepareServer(tmp_path / "c", tmp_path / "s2", box="66,36,38,38", port=port)
    finally:
        _post(u + "api/done", {})
        t.join(10)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_cli_interactive(tmp_path, capsys, monkeypatch):
    """`intertrack prepare ... --interactive --port N`: prints the URL, serves until done, prints
    the --click flags that repeat it and records them in config.yaml; a port in use is one line."""
    import yaml

    import intertrack.body.mediapipe_pose as toolenv
    from intertrack.cli.main import main

    monkeypatch.setattr(toolenv, "PoseWorker", lambda **kw: FakeSegmenter())
    gts = _clip(tmp_path / "c", n=7, jump_at=4)
    port = _free_port()
    answers = {}

    def user():
        u = f"http://127.0.0.1:{port}/"
        for _ in range(600):
            try:
                urllib.request.urlopen(u + "api/state", timeout=2)
                break
            except (urllib.error.URLError, ConnectionError):
                time.sleep(0.1)
        answers["clicks"] = _post(u + "api/clicks", {"frame": 4, "clicks": FIX})
        answers["done"] = _post(u + "api/done", {})

    th = threading.Thread(target=user, daemon=True)
    th.start()
    args = ["prepare", str(tmp_path / "c"), "--out", str(tmp_path / "s"), "--box", "66,36,38,38", "--K", "150,150,80,60"]
    assert main([*args, "--interactive", "--port", str(port)]) == 0
    th.join(10)
    out = capsys.readouterr().out
    assert f"http://127.0.0.1:{port}/" in out and "--click 4:143,55 --click 4:85,55,-" in out
    assert answers["clicks"][0] == 200 and answers["done"][0] == 200
    for i in range(4, 7):
        assert _object_iou(tmp_path / "s", i, gts[i]) > 0.8, i
    cfg = yaml.safe_load((tmp_path / "s" / "config.yaml").read_text())
    assert cfg["args"]["click"] == ["4:143,55", "4:85,55,-"] and cfg["args"]["qc"] == "warn"
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        p = busy.getsockname()[1]
        assert main([*args, "--interactive", "--port", str(p)]) == 2
    err = capsys.readouterr().err
    assert f"--port {p}: port {p} on 127.0.0.1 is in use" in err and len(err.strip().splitlines()) == 1
    assert main([*args, "--interactive", "--port", "70000"]) == 2
    assert "expected 0-65535" in capsys.readouterr().err


# ---------------------------------------------------------------- the page in headless Chromium


def _chromium() -> str | None:
    for name in (os.environ.get("INTERTRACK_CHROMIUM"), "chromium", "chromium-browser", "google-chrome", "chrome"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


class _WebSocket:
    """The client side of RFC 6455, text frames only: what the DevTools protocol needs."""

    def __init__(self, url: str, timeout: float = 60.0):
        assert url.startswith("ws://")
        hostport, _, path = url[5:].partition("/")
        host, _, port = hostport.partition(":")
        self.sock = socket.create_connection((host, int(port)), timeout=timeout)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((f"GET /{path} HTTP/1.1\r\nHost: {hostport}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                           f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n").encode())  # fmt: skip
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = self.sock.recv(1)
            if not chunk:
                raise ConnectionError("websocket handshake: connection closed")
            head += chunk
        if not head.startswith(b"HTTP/1.1 101"):
            raise ConnectionError(f"websocket handshake refused: {head.splitlines()[0]!r}")

    def _exact(self, n: int) -> bytes:
        buf = b""
        while len(buf) < n:
            chunk = self.sock.recv(n - len(buf))
            if not chunk:
                raise ConnectionError("websocket closed")
            buf += chunk
        return buf

    def _frame(self, opcode: int, payload: bytes) -> None:
        n = len(payload)
        head = bytes([0x80 | opcode])
        head += bytes([0x80 | n]) if n < 126 else bytes([0x80 | 126]) + struct.pack(">H", n) if n < 65536 \
            else bytes([0x80 | 127]) + struct.pack(">Q", n)  # fmt: skip
        mask = os.urandom(4)
        self.sock.sendall(head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload)))

    def send(self, text: str) -> None:
        self._frame(0x1, text.encode())

    def recv(self) -> str:
        data = b""
        while True:
            b0, b1 = self._exact(2)
            n = b1 & 0x7F
            if n == 126:
                n = struct.unpack(">H", self._exact(2))[0]
            elif n == 127:
                n = struct.unpack(">Q", self._exact(8))[0]
            mask = self._exact(4) if b1 & 0x80 else None
            payload = self._exact(n)
            if mask:
                payload = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
            opcode = b0 & 0x0F
            if opcode == 0x9:
                self._frame(0xA, payload)
                continue
            if opcode == 0x8:
                raise ConnectionError("websocket closed by the browser")
            if opcode in (0x0, 0x1, 0x2):
                data += payload
                if b0 & 0x80:
                    return data.decode()

    def close(self) -> None:
        try:
            self._frame(0x8, b"")
        finally:
            self.sock.close()


class _Page:
    """One tab of headless Chromium over the DevTools protocol."""

    def __init__(self, ws: _WebSocket):
        self.ws, self.next_id = ws, 0

    def call(self, method: str, **params):
        self.next_id += 1
        self.ws.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv())
            if msg.get("id") == self.next_id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})

    def js(self, expr: str):
        r = self.call("Runtime.evaluate", expression=expr, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in r:
            raise RuntimeError(f"{expr}: {r['exceptionDetails']}")
        return r["result"].get("value")

    def wait(self, expr: str, timeout: float = 60.0):
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            v = self.js(expr)
            if v:
                return v
            time.sleep(0.1)
        status = self.js("document.body.dataset.status + ': ' + document.getElementById('status').textContent")
        raise TimeoutError(f"{expr} still false after {timeout} s; the page says {status!r}")

    def click(self, x: float, y: float, *, shift: bool = False) -> None:
        for kind in ("mousePressed", "mouseReleased"):
            self.call("Input.dispatchMouseEvent", type=kind, x=x, y=y, button="left", clickCount=1, modifiers=8 if shift else 0)

    def click_element(self, sel: str) -> None:
        r = self.js(f"(() => {{ const b = document.querySelector({json.dumps(sel)}).getBoundingClientRect();"
                    " return [b.left + b.width / 2, b.top + b.height / 2]; })()")  # fmt: skip
        self.click(*r)

    def key(self, key: str, code: int) -> None:
        for kind in ("keyDown", "keyUp"):
            self.call("Input.dispatchKeyEvent", type=kind, key=key, code=key, windowsVirtualKeyCode=code)


# pixels of the shown picture (drawn into a canvas: the page's own image, same origin)
PIXEL = """(() => { const i = document.getElementById('img'), c = document.createElement('canvas');
  c.width = i.naturalWidth; c.height = i.naturalHeight; const g = c.getContext('2d'); g.drawImage(i, 0, 0);
  return Array.from(g.getImageData(%d, %d, 1, 1).data); })()"""


@pytest.fixture
def chromium(tmp_path):
    exe = _chromium()
    if exe is None:
        pytest.skip("no Chromium binary found (chromium, chromium-browser, google-chrome or $INTERTRACK_CHROMIUM); "
                    "Debian: apt-get install chromium")  # fmt: skip
    profile = tmp_path / "chromium-profile"
    proc = subprocess.Popen([exe, "--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                             "--no-first-run", "--no-default-browser-check", "--disable-extensions",
                             "--remote-debugging-port=0", "--remote-debugging-address=127.0.0.1",
                             f"--user-data-dir={profile}", "--window-size=1000,800", "about:blank"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)  # fmt: skip
    try:
        port_file = profile / "DevToolsActivePort"
        t0 = time.monotonic()
        while not (port_file.is_file() and port_file.read_text().strip()):
            if proc.poll() is not None:
                pytest.fail(f"{exe} exited at start: {proc.stderr.read().decode(errors='replace')[-2000:]}")
            if time.monotonic() - t0 > 90:
                pytest.fail(f"{exe} did not open its DevTools port in 90 s")
            time.sleep(0.1)
        port = int(port_file.read_text().split()[0])
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=30) as r:
            tab = next(t for t in json.loads(r.read()) if t["type"] == "page")
        ws = _WebSocket(tab["webSocketDebuggerUrl"])
        yield _Page(ws)
        ws.close()
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def test_page_in_headless_chromium(tmp_path, chromium):
    """The page loads, draws frame 0 with its masks, steps to frame 4 by the arrow key, takes a
    click and a shift-click on the picture, and "apply clicks" reruns the preparation: the page
    shows the new masks, the endpoint and the sequence have them; "done" ends the server."""
    srv, gts, t = _server(tmp_path)
    page = chromium
    page.call("Page.enable")
    page.call("Page.navigate", url=srv.url)
    page.wait("document.body && document.body.dataset.status === 'ready' && document.getElementById('img').dataset.loaded === '1:0'")
    assert page.js("document.getElementById('nframes').textContent") == "7"
    assert page.js("document.getElementById('img').naturalWidth") == 160
    assert "frames that failed a check" in page.js("document.getElementById('flaggedlist').textContent")
    g = page.js(PIXEL % (85, 55))[1]  # frame 0's object, tinted green
    rgb = np.asarray(Image.open(tmp_path / "s" / "frames" / "000000" / "rgb.png").convert("RGB"))[55, 85]
    assert g > rgb[1] and abs(g - (0.55 * rgb[1] + 0.45 * 255)) < 3
    for _ in range(4):
        page.key("ArrowRight", 39)
    page.wait("document.getElementById('img').dataset.loaded === '1:4'")
    assert page.js("document.getElementById('frameno').value") == "4"
    rgb4 = np.asarray(Image.open(tmp_path / "s" / "frames" / "000004" / "rgb.png").convert("RGB")).astype(int)
    tinted = 0.55 * rgb4[..., 1] + 0.45 * 255
    assert page.js(PIXEL % (150, 55))[1] == rgb4[55, 150, 1]  # the object's new place: not in the lost mask
    box = page.js("(() => { const b = document.getElementById('img').getBoundingClientRect(); return [b.left, b.top, b.width, b.height]; })()")
    x0, y0, bw, bh = box
    assert bw > 100

    def at(x, y):
        return x0 + (x + 0.5) * bw / 160, y0 + (y + 0.5) * bh / 120

    page.click(*at(143, 55))
    page.click(*at(85, 55), shift=True)
    assert page.js("document.querySelectorAll('#dots circle.pending.pos').length") == 1
    assert page.js("document.querySelectorAll('#dots circle.pending.neg').length") == 1
    page.click_element("#apply")
    page.wait("document.getElementById('img').dataset.loaded === '2:4' && document.body.dataset.status === 'ready'", timeout=120)
    assert page.js("document.querySelectorAll('#dots circle.applied').length") == 2
    assert page.js("document.querySelectorAll('#dots circle.pending').length") == 0
    assert "--click 4:143,55 --click 4:85,55,-" in page.js("document.getElementById('flags').textContent")
    # the shown frame has the new mask: the object's new place green, its old place not
    assert abs(page.js(PIXEL % (150, 55))[1] - tinted[55, 150]) < 3 and page.js(PIXEL % (85, 55))[1] == rgb4[55, 85, 1]
    f4 = json.loads(_get(srv.url + "api/frame/4.json")[1])
    assert f4["clicks"] == FIX and f4["version"] == 2
    for i in range(4, 7):
        assert _object_iou(tmp_path / "s", i, gts[i]) > 0.8, i
    page.click_element("#done")
    t.join(20)
    assert not t.is_alive()
    page.wait("document.body.dataset.status === 'done'")
    assert srv.click_strings() == ("4:143,55", "4:85,55,-")
