"""MediaPipe pose worker: runs inside the *tool* environment (mediapipe 0.10.21, numpy < 2),
never imported by intertrack itself. Started by :class:`intertrack.body.mediapipe_pose.PoseWorker`.

Protocol (binary pipes; frames are answered in order, and the caller may send the next frame before
reading an answer, since frames are read on their own thread):
- in:  one JSON line of options; then per frame a JSON line ``{"cmd": "frame", "h": H, "w": W}``
  followed by ``H*W*3`` bytes of RGB uint8; ``{"cmd": "close"}`` (or EOF) ends.
- out: one JSON line ``{"ready": true, "mediapipe": ..., "numpy": ..., "models": ..., "mask_models": ...}``
  (``{"ready": false, "error": ...}`` when a model file asked for is missing); then per
  frame a JSON line ``{"found": bool, "landmarks": 33x5 [x, y, z, visibility, presence] (x, y
  normalised to the image), "world": 33x4 [x, y, z (metres, hip-centred), visibility]}``,
  followed, when found, by ``H*W`` bytes: the segmentation probability as uint8 (0..255), the mean
  of the probabilities of the models in the option ``mask_models`` (model complexities, the
  landmarks' own model among them; default that one alone) that found a person, in the frames
  where the landmarks' model found one (a person only another model finds is not taken: on a
  ProciGen-Video clip of a bent-over person those detections were poor, mask IoU 0.2-0.4).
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

    model = os.path.normpath(os.path.join(os.path.dirname(mp_pose.__file__), "..", "..", "modules", "pose_landmark"))
    files = {1: "pose_landmark_full.tflite", 2: "pose_landmark_heavy.tflite", 0: "pose_landmark_lite.tflite"}
    main_c = int(opts.get("model_complexity", 1))
    mask_c = [int(c) for c in opts.get("mask_models", [main_c])]
    if main_c not in mask_c:
        send({"ready": False, "error": f"mask_models {mask_c} must include the landmarks' model {main_c}"})
        return 3
    # a model file that is not there would be downloaded by mediapipe: refuse instead
    missing = [files[c] for c in {main_c, *mask_c} if not os.path.isfile(os.path.join(model, files[c]))]
    if missing:
        send({"ready": False, "error": f"{', '.join(missing)} not in {model}"})
        return 3

    def make(complexity):
        return mp_pose.Pose(
            static_image_mode=bool(opts.get("static", False)),
            model_complexity=complexity,
            enable_segmentation=True,
            smooth_segmentation=bool(opts.get("smooth", True)),
            smooth_landmarks=bool(opts.get("smooth", True)),
            min_detection_confidence=float(opts.get("min_detection_confidence", 0.5)),
            min_tracking_confidence=float(opts.get("min_tracking_confidence", 0.5)),
        )

    pose = make(main_c)
    extra = [make(c) for c in mask_c if c != main_c]  # more pose models whose masks are averaged in
    send({"ready": True, "mediapipe": mp.__version__, "numpy": np.__version__, "models": sorted(os.listdir(model)),
          "mask_models": mask_c})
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
        if r.pose_landmarks is None:  # the other models' masks only join a person the landmarks' model found
            send({"found": False})
            continue
        lm = [[p.x, p.y, p.z, p.visibility, p.presence] for p in r.pose_landmarks.landmark]
        wl = [[p.x, p.y, p.z, p.visibility] for p in r.pose_world_landmarks.landmark]
        masks = [r.segmentation_mask] + [p.process(img).segmentation_mask for p in extra]
        masks = [np.asarray(m, np.float32) for m in masks if m is not None]
        m = np.mean(masks, 0) if masks else np.zeros((h, w), np.float32)
        m8 = np.clip(m * 255.0 + 0.5, 0, 255).astype(np.uint8)
        send({"found": True, "landmarks": lm, "world": wl}, m8.tobytes())
    for p in [pose, *extra]:
        p.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
