"""``vcas brakelight IMAGE [--box x1,y1,x2,y2] [--json] [--config FILE]``: the classical brake-light
analysis (vcas.brakelight) of one picture of a vehicle's rear.

Prints ``{"state": "on"|"off", "score": <0..1>}`` with ``--json``, otherwise one line
``on  score 0.93  (lamp pair: yes, CHMSL: yes, night: no)``. The box defaults to the whole image;
a box reaching past the image is clipped to it. One picture has no history, so there is no
debounce and no brightness baseline (those need a tracked vehicle, as in ``vcas run``).
"""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from vcas.errors import UserError


def _parse_box(text: str) -> tuple[float, float, float, float]:
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 4:
        raise UserError(f"--box {text!r}: expected four numbers x1,y1,x2,y2 (pixels)")
    try:
        x1, y1, x2, y2 = (float(p) for p in parts)
    except ValueError:
        raise UserError(f"--box {text!r}: expected four numbers x1,y1,x2,y2 (pixels)") from None
    if not all(math.isfinite(v) for v in (x1, y1, x2, y2)):
        raise UserError(f"--box {text!r}: values must be finite")
    if x2 <= x1 or y2 <= y1:
        raise UserError(f"--box {text!r}: need x1 < x2 and y1 < y2")
    return x1, y1, x2, y2


def handler(args: argparse.Namespace) -> int:
    import cv2

    from vcas.brakelight import BrakeLightAnalyzer, BrakeLightConfig

    cfg = BrakeLightConfig()
    if args.config:
        from vcas.config import load_app_config

        cfg = load_app_config(args.config, validate=False).brakelight
    path = Path(args.image)
    if not path.exists():
        raise UserError(f"{path}: no such file")
    if not path.is_file():
        raise UserError(f"{path}: not a file")
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise UserError(f"{path}: not an image OpenCV can read")
    h, w = image.shape[:2]
    if args.box is None:
        if w < 4 or h < 4:
            raise UserError(f"{path}: a {w}x{h} image is too small to analyse (at least 4x4 px)")
        box = (0.0, 0.0, float(w), float(h))
    else:
        x1, y1, x2, y2 = _parse_box(args.box)
        box = (max(0.0, x1), max(0.0, y1), min(float(w), x2), min(float(h), y2))
        if box[2] - box[0] < 4 or box[3] - box[1] < 4:
            raise UserError(f"--box {args.box}: lies outside the {w}x{h} image (or is under 4 px)")
    state, obs = BrakeLightAnalyzer(cfg).classify_image(image, box)
    score = round(float(state.score), 3)
    if args.json:
        print(json.dumps({"state": state.state, "score": score}))
    else:
        yn = {True: "yes", False: "no"}
        print(f"{state.state:<3}  score {score:.2f}  (lamp pair: {yn[obs.pair is not None]}, "
              f"CHMSL: {yn[obs.chmsl is not None]}, night: {yn[obs.night]})")
    return 0


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser(
        "brakelight", help="brake lights on/off in one picture of a vehicle's rear",
        description="The classical brake-light analysis of one picture of a vehicle's rear "
                    "(lamp pair, CHMSL, night mode). Prints one line such as 'on  score 0.93  "
                    "(lamp pair: yes, CHMSL: yes, night: no)', or with --json "
                    "{\"state\": \"on\", \"score\": 0.93, ...}. One picture has no history: no "
                    "debounce and no brightness baseline (those need a tracked vehicle, as in "
                    "vcas run).")
    p.add_argument("image", metavar="IMAGE", help="picture file (anything OpenCV reads)")
    p.add_argument("--box", metavar="x1,y1,x2,y2", default=None,
                   help="the vehicle's box in pixels (default: the whole image); a box that "
                        "starts with a minus sign needs the = form: --box=-10,20,300,200")
    p.add_argument("--json", action="store_true", help='print {"state": ..., "score": ...}')
    p.add_argument("--config", metavar="FILE", default=None,
                   help="vcas TOML config whose [brakelight] section to use")
    p.set_defaults(func=handler)
