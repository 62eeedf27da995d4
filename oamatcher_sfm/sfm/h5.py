"""The h5 files of a run now live in `oamatcher_sfm.io.h5` (a file format, so the
IO layer); this name stays for code that imports it from here."""

from ..io.h5 import *  # noqa: F403
from ..io.h5 import _identity, _open  # noqa: F401
