"""`python -m sim.identification`: record an identification flight, or analyse one."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim.identification", description=__doc__)
    sub = parser.add_subparsers(dest="action", required=True)
    rec = sub.add_parser("record", help="fly the experiments against a running SITL")
    rec.add_argument("--dialect", choices=("ardupilot", "px4"), required=True)
    rec.add_argument("--url", required=True, help="pymavlink URL, e.g. udpin:127.0.0.1:14570")
    rec.add_argument("--rc-port", type=int, default=None,
                     help="ArduPilot SITL's RC input port (5501 + 10 x instance)")
    rec.add_argument("--hover-guess", type=float, default=0.45)
    rec.add_argument("--out", type=Path, required=True, help="the recording (JSON lines)")
    ana = sub.add_parser("analyse", help="identify the autopilot from a recording")
    ana.add_argument("recording", type=Path)
    ana.add_argument("--out", type=Path, default=None, help="write the result as JSON here")
    ovl = sub.add_parser("overlay", help="overlay a real SITL's flight and the stand-in's")
    ovl.add_argument("--real", type=Path, required=True, help="ibvs demo --autopilot ... output")
    ovl.add_argument("--standin", type=Path, required=True, help="ibvs demo --dialect ... output")
    ovl.add_argument("--title", default="real SITL against the stand-in")
    ovl.add_argument("--until", type=float, default=None, metavar="S",
                     help="score both flights again over S seconds from engagement")
    ovl.add_argument("--out", type=Path, required=True, help="the figure (.png)")
    fig = sub.add_parser("figure", help="a recording's responses against the stand-in's")
    fig.add_argument("recording", type=Path)
    fig.add_argument("--dialect", choices=("ardupilot", "px4"), required=True)
    fig.add_argument("--title", default="real SITL against the stand-in")
    fig.add_argument("--out", type=Path, required=True, help="the figure (.png)")
    args = parser.parse_args(argv)
    if args.action == "figure":
        from companion.dialect import Dialect
        from sim.config import load_sim_config
        from sim.identification.analysis import RecordingError
        from sim.identification.response_figure import dialect_config
        from sim.identification.response_figure import draw as draw_responses
        try:
            cfg = dialect_config(load_sim_config(), Dialect(args.dialect))
            draw_responses(args.recording, cfg, args.out, args.title)
        except (OSError, ValueError, RecordingError) as exc:
            print(f"cannot draw {args.recording}: {exc}", file=sys.stderr)
            return 1
        print(f"wrote {args.out}")
        return 0
    if args.action == "overlay":
        from sim.identification.overlay import OverlayError, draw
        try:
            scores = draw(args.real, args.standin, args.out, args.title, args.until)
        except (OSError, OverlayError) as exc:
            print(f"cannot overlay: {exc}", file=sys.stderr)
            return 1
        print(json.dumps(scores, indent=2))
        return 0 if all(v["within"] for v in scores.values()) else 2
    if args.action == "record":
        from sim.identification.driver import Recorder, RecorderError
        if not 0.05 < args.hover_guess < 0.95:
            parser.error("--hover-guess must be between 0.05 and 0.95")
        args.out.parent.mkdir(parents=True, exist_ok=True)
        recorder = Recorder(args.url, args.dialect, args.out, args.rc_port)
        try:
            recorder.run(args.hover_guess)
        except RecorderError as exc:
            print(f"identification flight failed: {exc}", file=sys.stderr)
            return 1
        finally:
            recorder.close()
        print(f"recorded {args.out}")
        return 0
    from sim.identification.analysis import RecordingError, analyse_file
    try:
        result = analyse_file(args.recording)
    except (OSError, RecordingError) as exc:
        print(f"cannot analyse {args.recording}: {exc}", file=sys.stderr)
        return 1
    text = json.dumps(result, indent=2)
    if args.out is not None:
        args.out.write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
