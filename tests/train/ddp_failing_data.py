"""`oamatcher-sfm train` under torchrun whose items 5 and on of rank 1 (the odd
ones: a step takes items step * 2 + rank) cannot be read."""

import sys

from oamatcher_sfm.cli import main
from oamatcher_sfm.errors import ImageError
from oamatcher_sfm.train.datasets.homography import HomographyPairs

item = HomographyPairs.__getitem__


def failing(self, n):
    if n >= 5 and n % 2:
        raise ImageError(f"photo{n}.jpg", "truncated")
    return item(self, n)


HomographyPairs.__getitem__ = failing
sys.exit(main(sys.argv[1:]))
