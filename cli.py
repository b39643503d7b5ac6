# SPDX-License-Identifier: GPL-3.0-or-later
"""The ``facsplus`` command line (DESIGN.md "Command line").

One ``main(argv) -> int`` serves both entry points: ``./facsplus`` in a shell (the repository's
environment, Blender as the ``bpy`` module) and ``blender --command facsplus`` (registered with
``bpy.utils.register_cli_command``).  Both start from an empty factory scene, so they write the same
.blend.  Every failure is one line on stderr and a documented exit code, never a traceback.
"""
from __future__ import annotations

import argparse
import io
import os
import sys
import time
from pathlib import Path

from . import __version__

EXIT_OK, EXIT_PROCESSING, EXIT_USAGE, EXIT_INPUT, EXIT_NO_FACE, EXIT_OUTPUT = 0, 1, 2, 3, 4, 5
EXIT_INTERRUPTED = 130

PROG = "facsplus"


class UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2, no usage dump
        raise UsageError(message)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog=PROG, description="FACS+: muscle actuations from video of a face "
                "(Essa 1995), written as Blender animation, CSV, JSON and NumPy results.")
    p.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    c = sub.add_parser("convert", help="analyse videos and write .blend/CSV/JSON/result files",
                       description="Analyse each VIDEO: place the face (landmarks or automatic), "
                       "track it, recover the 36 muscle actuations, write the outputs.",
                       epilog="Environment: FACSPLUS_QUALITY=fast (default: one analysis pass a "
                       "frame, faces analysed at up to 200 px) or accurate (up to four passes, up to "
                       "320 px, about 11x slower); "
                       "FACSPLUS_THREADS (OpenCV threads outside the tracking loop); FACSPLUS_CACHE_DIR (model cache).")
    c.add_argument("videos", nargs="+", metavar="VIDEO")
    c.add_argument("--landmarks", metavar="FILE", help="landmark JSON (default with several "
                   "videos: <stem>.landmarks.json beside each; else automatic placement)")
    c.add_argument("--out", metavar="OUT.blend", help="Blender file with the animated face")
    c.add_argument("--csv", metavar="OUT.csv", help="per-frame table (pose, landmarks, actuations, AUs)")
    c.add_argument("--json", metavar="OUT.json", help="run metadata and timings")
    c.add_argument("--result", metavar="OUT.npz", help="everything the estimator outputs per frame")
    c.add_argument("--out-dir", metavar="DIR", help="write <stem>.blend/.csv/.json/.npz here")
    c.add_argument("--start", type=int, metavar="N", help="first frame to report (default: landmark frame)")
    c.add_argument("--end", type=int, metavar="M", help="last frame, inclusive (default: last)")
    c.add_argument("--quiet", action="store_true", help="no progress on stderr")

    t = sub.add_parser("train", help="build an expression database from labelled takes",
                       epilog="Videos are converted with FACSPLUS_QUALITY (default here: accurate); "
                       "the database records the preset and 'recognize' converts with it.")
    t.add_argument("list_csv", metavar="LIST.csv", help="columns video,landmarks,label,subject")
    t.add_argument("-o", "--output", required=True, metavar="DB.json")
    t.add_argument("--temporal", action="store_true", help="add the temporal profile to the feature")

    r = sub.add_parser("recognize", help="find expression events and rank the classes",
                       epilog="A video is converted with the analysis preset the database was "
                       "built with (the shipped one: accurate).")
    r.add_argument("input", metavar="VIDEO|RESULT.npz")
    r.add_argument("--landmarks", metavar="FILE")
    r.add_argument("--db", metavar="DB.json", help="default: the database shipped with FACS+")
    r.add_argument("--json", action="store_true", help="only the JSON result on stdout")

    b = sub.add_parser("basis", help="FACS+ basis: principal components of observed deformations")
    b.add_argument("results", nargs="+", metavar="RESULT.npz")
    b.add_argument("-o", "--output", required=True, metavar="BASIS.npz")

    rp = sub.add_parser("report", help="the thesis's figures for one result, as PNG")
    rp.add_argument("result", metavar="RESULT.npz")
    rp.add_argument("-o", "--output", required=True, metavar="DIR")
    return p


def _fail(code: int, message: str) -> int:
    sys.stderr.write(f"{PROG}: {message}\n")
    sys.stderr.flush()
    return code


class _Progress:
    def __init__(self, label: str, quiet: bool):
        self.label, self.quiet, self._last = label, quiet, 0.0

    def __call__(self, done: int, total: int, fps: float) -> None:
        now = time.perf_counter()
        if self.quiet or (now - self._last < 0.5 and done < total):
            return
        self._last = now
        left = (total - done) / fps if fps > 0 else 0.0
        sys.stderr.write(f"\r{self.label}: frame {done}/{total}  {fps:6.1f} frames/s  "
                         f"{int(left // 60)}:{int(left % 60):02d} left ")
        self._open_line = done < total
        if done >= total:
            sys.stderr.write("\n")
        sys.stderr.flush()

    def finish(self) -> None:
        """End a progress line the stream left unfinished (it stopped before the last frame)."""
        if getattr(self, "_open_line", False):
            sys.stderr.write("\n")
            sys.stderr.flush()
            self._open_line = False


def _targets(args, video: Path, several: bool) -> dict[str, Path]:
    if args.out_dir:
        folder = Path(args.out_dir)
        return {kind: folder / f"{video.stem}.{ext}" for kind, ext in
                (("blend", "blend"), ("csv", "csv"), ("json", "json"), ("result", "npz"))}
    if several:
        raise UsageError("several videos need --out-dir")
    return {k: Path(v) for k, v in (("blend", args.out), ("csv", args.csv), ("json", args.json),
                                    ("result", args.result)) if v}


def _blender_version() -> str | None:
    bpy = sys.modules.get("bpy")
    return bpy.app.version_string if bpy is not None else None


def convert_one(video: Path, landmarks_path: Path | None, targets: dict[str, Path], *,
                start: int | None, end: int | None, quiet: bool) -> None:
    """Convert one video; raises the solver's exceptions (mapped to exit codes by the caller)."""
    from .solver import landmarks as lm_io
    from .solver import outputs, pipeline
    from .solver.video import probe_video

    info = probe_video(video)
    landmarks = lm_io.load_landmarks(landmarks_path, info.image_size) if landmarks_path else None
    if landmarks is None:       # (DESIGN.md: one line says so; not progress, so --quiet keeps it)
        _say_automatic_placement(video, start or 0)
    with outputs.OutputSet(targets) as out:
        out.check_writable()  # fail with exit 5 before the long work, not after it
        progress = _Progress(video.name, quiet)
        result = pipeline.run_conversion(video, landmarks, start, end, video=info, progress=progress)
        progress.finish()
        _say_early_end(video, result)      # (not progress: shown with --quiet too)
        timings = result.timings
        if "blend" in targets:
            t0 = time.perf_counter()
            keyframe_s = write_blend(result, out.temp("blend"))
            timings["keyframes"] = keyframe_s
            timings["save"] = time.perf_counter() - t0 - keyframe_s
        timings["total"] = timings.get("total", 0.0) + timings.get("keyframes", 0.0) + timings.get("save", 0.0)
        meta = pipeline.metadata(result, facsplus_version=__version__,
                                 blender_version=_blender_version(),
                                 parameters={"start": int(result.frames[0]), "end": int(result.frames[-1])})
        if "csv" in targets:
            outputs.write_csv(out.temp("csv"), result)
        if "result" in targets:
            outputs.write_result(out.temp("result"), result, meta)
        if "json" in targets:
            outputs.write_json(out.temp("json"), meta)
    if not quiet:
        sys.stderr.write(f"{PROG}: {video.name}: wrote {', '.join(str(p) for p in targets.values())}\n")


def write_blend(result, path: Path) -> float:
    """Build the conversion's scene from an empty factory scene and save it; returns keyframe time."""
    import bpy

    from .facsplus_addon import scene as scene_io

    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    t0 = time.perf_counter()
    scene_io.write_conversion(bpy.context.scene, result)
    keyframes = time.perf_counter() - t0
    # Saving over the reserved temporary would leave Blender's ".blend1" backup of it behind.
    path.unlink(missing_ok=True)
    # Blender's "Info: Saved ..." must not mix into a command's stdout, and it names the hidden
    # temporary, not the file the user asked for (convert_one says what it wrote).
    with _stdout_silenced():
        bpy.ops.wm.save_as_mainfile(filepath=str(path), copy=True, check_existing=False)
    return keyframes


class _stdout_silenced:
    """Silence standard output for a block, at file descriptor 1 (Blender prints from C) and at
    ``sys.stdout`` (operator reports go through Python's, which need not write to descriptor 1)."""

    def __enter__(self):
        sys.stdout.flush()
        self._saved = os.dup(1)
        null = os.open(os.devnull, os.O_WRONLY)
        os.dup2(null, 1)
        os.close(null)
        self._saved_stdout, sys.stdout = sys.stdout, io.StringIO()

    def __exit__(self, *exc):
        sys.stdout = self._saved_stdout
        sys.stdout.flush()
        os.dup2(self._saved, 1)
        os.close(self._saved)
        return False


def _convert(args) -> int:
    from .solver.landmarks import LandmarkError, LandmarkFileError
    from .solver.pipeline import ConversionCancelled, PlacementError
    from .solver.video import VideoError

    try:
        from .solver.placement import NoFaceError
    except ImportError:  # pragma: no cover - placement always ships
        NoFaceError = RuntimeError

    from .solver.pipeline import QualityError, quality_preset

    try:
        quality_preset()            # a bad $FACSPLUS_QUALITY is a usage error, before any work
    except QualityError as exc:
        raise UsageError(str(exc)) from None
    threads = os.environ.get("FACSPLUS_THREADS")
    if threads and not (threads.strip().isdigit() and int(threads) >= 1):
        raise UsageError(f"FACSPLUS_THREADS={threads!r}: give a whole number of threads, 1 or more")
    for flag, value in (("--start", args.start), ("--end", args.end)):
        if value is not None and value < 0:
            raise UsageError(f"{flag} {value}: frames are numbered from 0")
    videos = [Path(v) for v in args.videos]
    several = len(videos) > 1
    if not (args.out or args.csv or args.json or args.result or args.out_dir):
        raise UsageError("no output requested: give --out, --csv, --json, --result or --out-dir")
    if several and args.landmarks:
        raise UsageError("--landmarks names one file; with several videos put "
                         "<stem>.landmarks.json beside each")
    if args.out_dir and not Path(args.out_dir).is_dir():
        return _fail(EXIT_OUTPUT, f"output folder does not exist: {args.out_dir}")
    if several and not args.out_dir:
        raise UsageError("several videos need --out-dir")
    if several:
        stems = [v.stem for v in videos]
        same = sorted({s for s in stems if stems.count(s) > 1})
        if same:
            raise UsageError(f"several videos named {same[0]}.*: their outputs in --out-dir would "
                             "overwrite each other")
    # A batch goes on past a video that fails (each failure one line naming it) and exits with
    # the first failure's code; an interrupt stops it.
    first_failure = EXIT_OK
    for video in videos:
        if args.landmarks:
            lm_path = Path(args.landmarks)
        else:
            beside = video.with_name(f"{video.stem}.landmarks.json")
            lm_path = beside if several and beside.exists() else None
        code, message = EXIT_OK, ""
        try:
            convert_one(video, lm_path, _targets(args, video, several), start=args.start,
                        end=args.end, quiet=args.quiet)
        except LandmarkFileError as exc:
            code, message = EXIT_INPUT, str(exc)
        except (LandmarkError, PlacementError) as exc:
            code, message = EXIT_USAGE, str(exc)
        except VideoError as exc:
            code, message = EXIT_INPUT, str(exc)
        except NoFaceError as exc:
            code, message = EXIT_NO_FACE, f"{video.name}: {exc}"
        except ConversionCancelled:
            return _fail(EXIT_INTERRUPTED, "interrupted; nothing written"
                         + (f" for {video.name}" if several else ""))
        except OSError as exc:
            target = exc.filename or ""
            code, message = EXIT_OUTPUT, f"cannot write {target}: {exc.strerror or exc}".replace("  ", " ")
        if code != EXIT_OK:
            if several and str(video) not in message and video.name not in message:
                message = f"{video.name}: {message}"
            _fail(code, message)
            first_failure = first_failure or code
    return first_failure


def _analysis(args) -> int:
    from .solver import recognition, report

    if args.command == "train":
        return recognition.train_command(args.list_csv, args.output, temporal=args.temporal,
                                         convert=_convert_for_analysis)
    if args.command == "recognize":
        return recognition.recognize_command(args.input, landmarks=args.landmarks, db=args.db,
                                             as_json=args.json, convert=_convert_for_analysis,
                                             stdout=sys.stdout, stderr=sys.stderr)
    if args.command == "basis":
        return recognition.basis_command(args.results, args.output)
    return report.report_command(args.result, args.output)


def _convert_for_analysis(video, landmarks=None, quality=None):
    from .solver import landmarks as lm_io
    from .solver import pipeline
    from .solver.video import probe_video

    info = probe_video(video)
    lm = lm_io.load_landmarks(landmarks, info.image_size) if landmarks else None
    if lm is None:          # (the same lines as convert's: a choice made for the user, a cut-off)
        _say_automatic_placement(video, 0)
    result = pipeline.run_conversion(video, lm, video=info, quality=quality)
    _say_early_end(video, result)
    return result


def _say_automatic_placement(video, frame: int) -> None:
    sys.stderr.write(f"{PROG}: {Path(video).name}: no landmarks given, placing the face "
                     f"automatically on frame {frame}\n")


def _say_early_end(video, result) -> None:
    notice = result.early_end_notice()
    if notice:
        sys.stderr.write(f"{PROG}: {Path(video).name}: {notice}\n")


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    try:
        try:
            args = parser.parse_args(argv)
        except SystemExit as exc:  # --help / --version
            return int(exc.code or 0)
        if args.command is None:
            parser.print_help(sys.stderr)
            return EXIT_USAGE
        if args.command == "convert":
            return _convert(args)
        return _analysis(args)
    except UsageError as exc:
        return _fail(EXIT_USAGE, f"{exc} (see '{PROG} --help')")
    except KeyboardInterrupt:
        return _fail(EXIT_INTERRUPTED, "interrupted; nothing written")
    except Exception as exc:  # the promise: one line, never a traceback
        if os.environ.get("FACSPLUS_DEBUG"):
            raise
        return _fail(EXIT_PROCESSING, f"error: {type(exc).__name__}: {exc}".splitlines()[0])
