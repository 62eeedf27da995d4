"""`oamatcher-sfm train` under torchrun whose disk is full from rank 0's third
write of the file named by $FULL_AT on (`last.pt.tmp`: the checkpoint;
`losses.jsonl`: the log); the first two are written."""

import builtins
import errno
import os
import sys

from oamatcher_sfm.cli import main
from oamatcher_sfm.io import lists
from oamatcher_sfm.model import checkpoint

writes = []


def opened(path, mode="r", *args, **kwargs):
    if str(path).endswith(os.environ["FULL_AT"]) and mode in ("wb", "a"):
        writes.append(path)
        if len(writes) >= 3:
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
    return builtins.open(path, mode, *args, **kwargs)


checkpoint.open = opened
lists.open = opened
sys.exit(main(sys.argv[1:]))
