"""Train OAMatcher on MegaDepth (LoFTR scene-info files, images and depth h5).

The options of ``oamatcher-sfm train --preset megadepth``; under torchrun, DDP:

    torchrun --nproc_per_node=8 pipelines/train_megadepth.py --data /data/megadepth \\
        --scene-info /data/megadepth/index/scene_info_0.1_0.7 --out runs/md \\
        --batch-size 4
"""

from __future__ import annotations

import argparse
import sys

from oamatcher_sfm.cli import main

if __name__ == "__main__":
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--preset")
    known, _ = parser.parse_known_args()
    extra = [] if known.preset else ["--preset", "megadepth"]
    sys.exit(main(["train", *extra, *sys.argv[1:]]))
