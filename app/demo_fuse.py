"""``make demo``: the main job end to end on the simulated bench, headless.

1. render the ``glass-door`` scene (a cart behind a glass door, 10⁻² lx, 25 frames per angle);
2. calibrate — here with the simulator's TRUE calibration (``polarfuse sim truth-calib``), said
   so in the output, until the board route of the calibration commands lands;
3. fuse (``polarfuse fuse``): the glass, the coloured cloud, the blind zone filled, the range;
4. score against the truth (``polarfuse sim score``) and print the range beside the truth and
   where the report is.

Each step is the CLI verb a user would type, run in-process.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    from app.cli import main as cli

    p = argparse.ArgumentParser(prog="python -m app.demo", description=__doc__.splitlines()[0])
    p.add_argument("--out", default=str(Path(tempfile.gettempdir()) / "polarfuse-demo"),
                   help="session folder to (re)create (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="scene and noise seed")
    p.add_argument("--lux", type=float, default=1e-2, help="scene illuminance, lx")
    p.add_argument("--frames-per-angle", type=int, default=25)
    args = p.parse_args(argv)
    session = Path(args.out)
    calib = session / "calibration.json"
    steps = [
        ("render glass-door", ["sim", "render", "--scene", "glass-door", "--out", str(session),
                               "--seed", str(args.seed), "--lux", str(args.lux),
                               "--frames-per-angle", str(args.frames_per_angle),
                               "--overwrite"]),
        ("calibrate: the simulator's TRUE calibration (sim truth-calib), not a measurement",
         ["sim", "truth-calib", str(session), "--out", str(calib), "--overwrite"]),
        ("fuse", ["fuse", str(session), "--calib", str(calib), "--overwrite"]),
        ("score against the truth", ["sim", "score", str(session)]),
    ]
    for title, argv_step in steps:
        print(f"== {title}", flush=True)
        rc = cli(argv_step)
        if rc != 0:
            print(f"demo: step '{title}' failed (exit {rc})", file=sys.stderr)
            return rc
    score = json.loads((session / "fusion" / "score.json").read_text())
    print("== result")
    for t in score["targets"]:
        if "range_error_m" in t:
            print(f"{t['name']}: range {t['range_m']:.3f} m ± {t['sigma_m']:.3f} m, truth "
                  f"{t['true_range_m']:.3f} m, error {100 * t['range_error_m']:+.1f} cm "
                  f"({t['range_error_pct']:+.2f} %), lateral {100 * t['lateral_error_m']:.1f} cm")
        else:
            print(f"{t['name']}: case {t['case']}, interval holds the truth "
                  f"({t['true_range_m']:.3f} m): {t['interval_contains_truth']}")
    if not score["targets"]:
        print("no target was found behind the pane")
    print(f"report: {session / 'fusion' / 'report.html'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
