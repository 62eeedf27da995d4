"""oamatcher-sfm: OAMatcher detector-free matching for COLMAP / pycolmap SfM."""

__version__ = "0.1.0"

__all__ = ["Matcher", "MatcherConfig", "__version__"]


def __getattr__(name: str):
    # Lazy so that `import oamatcher_sfm` stays cheap and side-effect free.
    if name in ("Matcher", "MatcherConfig"):
        from . import matcher

        return getattr(matcher, name)
    raise AttributeError(name)
