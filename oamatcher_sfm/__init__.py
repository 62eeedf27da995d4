"""oamatcher-sfm: OAMatcher detector-free matching for COLMAP / pycolmap SfM."""

import sys


def _zlib_before_pycolmap() -> bool:
    """Whether zlib or cv2 was loaded before pycolmap in this process.

    The pycolmap wheel brings a libz whose stream layout differs from the one
    Python's zlib and OpenCV's PNG writer are built against; loaded first, it takes
    their deflate calls and the process aborts. Importing zlib here, before any
    module of this package imports pycolmap, keeps them on their own libz.
    """
    order = list(sys.modules)
    if "pycolmap" not in sys.modules:
        return True
    first = min(
        (order.index(n) for n in ("zlib", "cv2") if n in sys.modules),
        default=len(order),
    )
    return first < order.index("pycolmap")


ZLIB_SAFE = _zlib_before_pycolmap()

import zlib  # noqa: E402, F401  (see _zlib_before_pycolmap)

__version__ = "0.1.0"

__all__ = ["Matcher", "MatcherConfig", "__version__"]


def __getattr__(name: str):
    # Lazy so that `import oamatcher_sfm` stays cheap and side-effect free.
    if name in ("Matcher", "MatcherConfig"):
        from . import matcher

        return getattr(matcher, name)
    raise AttributeError(name)
