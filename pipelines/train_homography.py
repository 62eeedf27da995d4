"""Train OAMatcher on self-supervised homography pairs from a photo folder.

The options of ``oamatcher-sfm train --preset homography``; under torchrun, DDP:

    python pipelines/train_homography.py --data ../shared/data/train_photos \\
        --out runs/h --threads 1
    torchrun --nproc_per_node=8 pipelines/train_homography.py --data photos/ \\
        --out runs/h
"""

from __future__ import annotations

import argparse
import sys

from oamatcher_sfm.cli import main

if __name__ == "__main__":
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--preset")
    known, _ = parser.parse_known_args()
    extra = [] if known.preset else ["--preset", "homography"]
    sys.exit(main(["train", *extra, *sys.argv[1:]]))
