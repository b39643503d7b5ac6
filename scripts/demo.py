"""``make demo``: convert the bundled default clip (or ``--video``/``--landmarks``) end to end.

The default clip is made by the project itself, deterministically: the astronaut photo that
scikit-image ships, animated by the physical face model (neutral → smile → neutral → raised brows →
neutral, with a little head motion, camera noise and an mp4v round trip — the round-trip generator
of :mod:`solver.roundtrip`).  The conversion is exactly ``./facsplus convert``; then the synthesized
face is rendered headless with Workbench beside the input as a preview.

Writes ``out/demo.blend``, ``out/demo.csv``, ``out/demo.json``, ``out/demo_result.npz``,
``out/demo_preview.mp4`` and ``out/demo_preview.png`` (a strip of six frames).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
from run_cli import load_package  # noqa: E402

OUT = ROOT / "out"
FPS = 25.0


def demo_actuations(frames_per_phase: int = 30) -> np.ndarray:
    """(T, 36): smile, then raised brows, each with application, hold and release (§6.1.2)."""
    from facsplus.solver.actuators import expression_actuations

    t = np.arange(frames_per_phase, dtype=np.float64) / frames_per_phase
    envelope = np.clip(np.minimum(t / 0.35, (1.0 - t) / 0.35), 0.0, 1.0)
    envelope = 0.5 - 0.5 * np.cos(np.pi * envelope)
    rest = np.zeros((8, 36))
    smile = envelope[:, None] * expression_actuations("smile", 0.8)[None]
    brow = envelope[:, None] * expression_actuations("raise_brow", 0.8)[None]
    return np.vstack([rest, smile, rest, brow, rest])


def make_default_clip(video: Path, landmarks: Path) -> None:
    """Render the default clip with the round-trip generator (a perturbed model: no inverse crime)."""
    import cv2

    from facsplus.solver import roundtrip
    from facsplus.solver.landmarks import LandmarkSet, save_landmarks

    ref = roundtrip.astronaut_frame()
    # The generating face is not the analysing one: a finer mesh, moved insertions, other stiffness.
    model, physics = roundtrip.perturbed_face(seed=3)
    placement = roundtrip.place_face(model, roundtrip.ASTRONAUT_LANDMARKS, roundtrip.ASTRONAUT_SIZE)
    acts = demo_actuations()
    clip = roundtrip.make_clip("demo", ref, model, placement, physics, FPS, frames=len(acts),
                               actuations=acts, codec=False, seed=5)
    frames = clip.frames
    h, w = ref.shape
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), FPS, (w, h))
    for f in frames:
        writer.write(cv2.cvtColor(f, cv2.COLOR_GRAY2BGR))
    writer.release()
    save_landmarks(landmarks, LandmarkSet(0, roundtrip.ASTRONAUT_SIZE, dict(roundtrip.ASTRONAUT_LANDMARKS)))


def render_preview(blend: Path, video: Path, out_mp4: Path, out_png: Path, every: int = 2) -> int:
    """Input | synthesized face (Workbench, headless), as an MP4 and a six-frame PNG strip."""
    import bpy
    import cv2

    from facsplus.cli import _stdout_silenced

    with _stdout_silenced():        # Blender's "Read blend" and one "Saved" line per frame
        bpy.ops.wm.open_mainfile(filepath=str(blend))
    scene = bpy.context.scene
    scene.render.engine = "BLENDER_WORKBENCH"
    scene.display.shading.light = "STUDIO"
    scene.display.shading.color_type = "SINGLE"
    scene.display.shading.single_color = (0.8, 0.62, 0.52)
    scene.view_settings.view_transform = "Standard"
    scene.render.film_transparent = False
    scene.render.image_settings.file_format = "PNG"
    from facsplus.solver.video import read_frames

    inputs = [f for _, _, f in read_frames(video)]
    with np.load(OUT / "demo_result.npz") as z:
        lm = z["landmarks_px"].reshape(-1, 2)
    lo, hi = lm.min(0), lm.max(0)
    pad = 0.55 * (hi - lo)
    height, width = inputs[0].shape[:2]
    x0, y0 = np.maximum(np.floor(lo - pad), 0).astype(int)
    x1, y1 = np.minimum(np.ceil(hi + pad), (width, height)).astype(int)
    zoom = max(1.0, 320.0 / (y1 - y0))
    tmp = OUT / ".preview_frame.png"
    composed = []
    for i in range(0, len(inputs), every):
        scene.frame_set(i + 1)
        scene.render.filepath = str(tmp)
        with _stdout_silenced():
            bpy.ops.render.render(write_still=True)
        synth = cv2.imread(str(tmp))
        synth = cv2.resize(synth, (inputs[i].shape[1], inputs[i].shape[0]))
        crop = lambda img: cv2.resize(img[y0:y1, x0:x1], None, fx=zoom, fy=zoom, interpolation=cv2.INTER_CUBIC)
        pair = np.hstack([crop(inputs[i]), crop(synth)])
        cv2.putText(pair, f"frame {i}", (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
        composed.append(pair)
    tmp.unlink(missing_ok=True)
    h, w = composed[0].shape[:2]
    writer = cv2.VideoWriter(str(out_mp4), cv2.VideoWriter_fourcc(*"mp4v"), FPS / every, (w, h))
    for c in composed:
        writer.write(c)
    writer.release()
    picks = np.linspace(0, len(composed) - 1, 6).round().astype(int)
    tiles = [cv2.resize(composed[k], (w // 2, h // 2), interpolation=cv2.INTER_AREA) for k in picks]
    strip = np.vstack([np.hstack(tiles[:3]), np.hstack(tiles[3:])])
    cv2.imwrite(str(out_png), strip)
    return len(composed)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Convert the default clip (or VIDEO) and render a preview.")
    ap.add_argument("--video", help="a face video (default: the bundled generated clip)")
    ap.add_argument("--landmarks", help="landmark JSON for --video (default: automatic placement)")
    ap.add_argument("--no-preview", action="store_true")
    args = ap.parse_args(argv)
    OUT.mkdir(exist_ok=True)
    os.environ.setdefault("FACSPLUS_CACHE_DIR", str(OUT / "cache"))
    load_package(ROOT)
    from facsplus import cli

    if args.video:
        video = Path(args.video)
        landmarks = Path(args.landmarks) if args.landmarks else None
    else:
        video, landmarks = OUT / "demo_input.mp4", OUT / "demo_input.landmarks.json"
        if not video.exists() or not landmarks.exists():
            t0 = time.perf_counter()
            print("making the default clip (astronaut photo, smile then raised brows) ...", flush=True)
            make_default_clip(video, landmarks)
            print(f"  {video} ({time.perf_counter() - t0:.1f} s)")
    argv = ["convert", str(video), "--out", str(OUT / "demo.blend"), "--csv", str(OUT / "demo.csv"),
            "--json", str(OUT / "demo.json"), "--result", str(OUT / "demo_result.npz")]
    if landmarks:
        argv += ["--landmarks", str(landmarks)]
    code = cli.main(argv)
    if code != 0:
        return code
    meta = json.loads((OUT / "demo.json").read_text())
    if not args.no_preview:
        n = render_preview(OUT / "demo.blend", video, OUT / "demo_preview.mp4", OUT / "demo_preview.png")
        print(f"preview: {n} frames rendered with Workbench")
    print("\nFACS+ demo done:")
    for name in ("demo.blend", "demo.csv", "demo.json", "demo_result.npz", "demo_preview.mp4", "demo_preview.png"):
        if (OUT / name).exists():
            print(f"  {OUT / name}")
    print(f"  {meta['range'][1] - meta['range'][0] + 1} frames in {meta['timings_s']['total']:.1f} s; "
          "open out/demo.blend in Blender 5.0 and press play.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
