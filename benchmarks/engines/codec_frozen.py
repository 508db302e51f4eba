"""Which labelling errors on a heavily compressed video are pairs the codec left without their motion?

    .venv/bin/python benchmarks/engines/codec_frozen.py results/effect_videos [--base apartments-t01-l1 ...]

For each base video of camera_effects.py, the clean encode (``BASE--none``) and the crf 42 one
(``BASE--h264_heavy``) show the same walk. A pair whose clean frames change (mean absolute grey
difference > 1 at 48 px) but whose compressed frames do not (< 0.25, the labeler's no-motion
test) was frozen by the codec: the encoder repeated the frame, and the motion, if it shows at
all, lands in a later pair. "Partly" frozen: under half the clean change is left. Prints per base
video the labelling errors of the default labeler among frozen, partly frozen and other pairs.
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

import cv2
import numpy as np


def changes(path: Path) -> np.ndarray:
    from nolo.data.video import read_video

    small = [cv2.resize(cv2.cvtColor(f, cv2.COLOR_RGB2GRAY), (48, 48), interpolation=cv2.INTER_AREA).astype(np.float32)
             for f in read_video(path)]
    return np.array([np.abs(b - a).mean() for a, b in zip(small, small[1:], strict=False)])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("folder", help="the camera-effect folder (camera_effects.py OUT)")
    ap.add_argument("--base", nargs="*", default=None, help="base videos (default: every one with both encodes)")
    args = ap.parse_args(argv)
    folder = Path(args.folder)
    if not (folder / "index.json").is_file():
        ap.error(f"no index.json in {folder}: make the videos with camera_effects.py first")
    names = json.loads((folder / "index.json").read_text())
    bases = args.base or sorted({n.split("--")[0] for n in names if n.endswith("--h264_heavy") and n.replace("h264_heavy", "none") in names})
    missing = [b for b in bases if f"{b}--none" not in names or f"{b}--h264_heavy" not in names]
    if missing or not bases:
        ap.error(f"need both BASE--none and BASE--h264_heavy in {folder}, missing for {missing or 'every base'}")
    from nolo.labeling import label_video

    print("| video | pairs | errors | moving pairs frozen by the codec | partly frozen | errors on frozen | on partly frozen | on the rest | accuracy on the rest |")
    print("|---|---|---|---|---|---|---|---|---|")
    for base in bases:
        clean, coded = changes(folder / f"{base}--none.mp4"), changes(folder / f"{base}--h264_heavy.mp4")
        truth = np.load(folder / f"{base}--h264_heavy.npz")["actions"]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            wrong = label_video(folder / f"{base}--h264_heavy.mp4", decode_threads=1).actions != truth
        moving = clean > 1.0
        frozen = moving & (coded < 0.25)
        partly = moving & ~frozen & (coded < 0.5 * clean)
        rest = ~frozen & ~partly
        print(f"| {base} | {len(truth)} | {wrong.sum()} | {frozen.sum()} | {partly.sum()} | {(wrong & frozen).sum()} | "
              f"{(wrong & partly).sum()} | {(wrong & rest).sum()} | {100 * (~wrong[rest]).mean():.2f} % |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
