"""MediaPipe pose worker: runs inside the *tool* environment (mediapipe 0.10.21, numpy < 2),
never imported by intertrack itself. Started by :class:`intertrack.body.mediapipe_pose.PoseWorker`.

Protocol (binary pipes; frames are answered in order, and the caller may send the next frame before
reading an answer, since frames are read on their own thread):
- in:  one JSON line of options; then per frame a JSON line ``{"cmd": "frame", "h": H, "w": W}``
  followed by ``H*W*3`` bytes of RGB uint8; ``{"cmd": "close"}`` (or EOF) ends.
- out: one JSON line ``{"ready": true, "mediapipe": ..., "numpy": ..., "model": ...}``; then per
  frame a JSON line ``{"found": bool, "landmarks": 33x5 [x, y, z, visibility, presence] (x, y
  normalised to the image), "world": 33x4 [x, y, z (metres, hip-centred), visibility]}``,
  followed, when found, by ``H*W`` bytes: the segmentation probability as uint8 (0..255).
Only this script writes to the protocol channel: stdout is redirected to stderr at start, so a
library's stray print cannot corrupt it.
"""

import json
import os
import queue
import sys
import threading


def _read_exact(f, n):
    chunks, got = [], 0
    while got < n:
        b = f.read(n - got)
        if not b:
            raise EOFError(f"input closed after {got} of {n} bytes")
        chunks.append(b)
        got += len(b)
    return b"".join(chunks)


def main():
    out = os.fdopen(os.dup(1), "wb", buffering=0)
    os.dup2(2, 1)
    inp = sys.stdin.buffer

    def send(obj, payload=b""):
        out.write(json.dumps(obj).encode() + b"\n" + payload)

    line = inp.readline()
    if not line:
        return 0
    opts = json.loads(line)
    import mediapipe as mp
    import numpy as np
    from mediapipe.python.solutions import pose as mp_pose

    model = os.path.join(os.path.dirname(mp_pose.__file__), "..", "..", "modules", "pose_landmark")
    pose = mp_pose.Pose(
        static_image_mode=bool(opts.get("static", False)),
        model_complexity=int(opts.get("model_complexity", 1)),
        enable_segmentation=True,
        smooth_segmentation=bool(opts.get("smooth", True)),
        smooth_landmarks=bool(opts.get("smooth", True)),
        min_detection_confidence=float(opts.get("min_detection_confidence", 0.5)),
        min_tracking_confidence=float(opts.get("min_tracking_confidence", 0.5)),
    )
    send({"ready": True, "mediapipe": mp.__version__, "numpy": np.__version__,
          "models": sorted(os.listdir(os.path.normpath(model)))})
    # frames are read on a thread: the caller sends frame t+1 before it reads the answer to frame t,
    # so reading must not wait for the answer to be taken off the pipe
    frames = queue.Queue()

    def reader():
        try:
            while True:
                line = inp.readline()
                if not line:
                    break
                msg = json.loads(line)
                if msg.get("cmd") == "close":
                    break
                h, w = int(msg["h"]), int(msg["w"])
                frames.put(np.frombuffer(_read_exact(inp, h * w * 3), np.uint8).reshape(h, w, 3))
        finally:
            frames.put(None)

    threading.Thread(target=reader, daemon=True).start()
    while True:
        img = frames.get()
        if img is None:
            break
        h, w = img.shape[:2]
        r = pose.process(img)
        if r.pose_landmarks is None:
            send({"found": False})
            continue
        lm = [[p.x, p.y, p.z, p.visibility, p.presence] for p in r.pose_landmarks.landmark]
        wl = [[p.x, p.y, p.z, p.visibility] for p in r.pose_world_landmarks.landmark]
        m = r.segmentation_mask
        if m is None:
            m = np.zeros((h, w), np.float32)
        m8 = np.clip(np.asarray(m, np.float32) * 255.0 + 0.5, 0, 255).astype(np.uint8)
        send({"found": True, "landmarks": lm, "world": wl}, m8.tobytes())
    pose.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
