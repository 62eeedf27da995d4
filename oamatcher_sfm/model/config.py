"""Architecture configuration of OAMatcher: one frozen dataclass per block.

Presets are functions returning fresh objects, so nothing module-level is ever
edited in place. Names follow the paper (``../shared/papers/oamatcher.tex``,
sections Methodology and Implementation Details).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class BackboneConfig:
    """ResNet18-FPN in the layout of LoFTR's ``ResNetFPN_8_2``."""

    initial_dim: int = 128  # channels of the stem conv (LoFTR: 128)
    block_dims: tuple[int, int, int] = (128, 196, 256)  # 1/2, 1/4, 1/8 stages


@dataclass(frozen=True)
class TransformerConfig:
    """Transformer Encoder Layers (TEL) of EITM, OATM and the refinement block.

    Widths come from the backbone: coarse layers use ``block_dims[2]``, the
    refinement layers ``block_dims[0]``.
    """

    nhead: int = 8  # heads of the linear attention
    gamma: int = 4  # FFN scale rate: expand by gamma/2, then 1/gamma
    eitm_rounds: int = 2  # L1: self+cross rounds over all keypoints
    oatm_rounds: int = 2  # L2: self+cross rounds over co-visible keypoints
    fine_rounds: int = 2  # L3: self+cross rounds inside the w x w windows
    depthwise_conv: bool = True  # 3x3 depth-wise conv in the FFN (ablation switch)


@dataclass(frozen=True)
class OverlapConfig:
    """Overlapping Areas Prediction Module (OAPM)."""

    enabled: bool = True  # False: "without OAPM", 2*(L1+L2) rounds over all keypoints
    close_kernel: int = 10  # k of the morphological close, in 1/8 cells
    min_keypoints: int = 8  # fewer selected cells than this: fall back to all cells


@dataclass(frozen=True)
class MatchingConfig:
    """Matches Proposal Block (MPB) and Matches Refinement Block (MRB)."""

    threshold: float = 0.2  # rho on the co-visible dual-softmax G_oa
    temperature: float = 0.1  # dual-softmax temperature on the inner products
    chunk_size: int = 1024  # rows of S computed at once at inference (memory bound)
    refine: bool = True  # False: "without refinement", coarse matches are final
    window: int = 5  # w of the fine windows (1/2 resolution)
    max_matches_train: int = 2048  # cap of coarse matches refined per batch in training


@dataclass(frozen=True)
class OAMatcherConfig:
    """Everything that defines the network's architecture and thresholds."""

    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    transformer: TransformerConfig = field(default_factory=TransformerConfig)
    overlap: OverlapConfig = field(default_factory=OverlapConfig)
    matching: MatchingConfig = field(default_factory=MatchingConfig)

    @property
    def coarse_dim(self) -> int:
        return self.backbone.block_dims[2]

    @property
    def fine_dim(self) -> int:
        return self.backbone.block_dims[0]

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> OAMatcherConfig:
        """Build from a nested dict; an unknown key raises ``KeyError`` naming it."""
        return config_from_dict(cls, d)

    def replace(self, **overrides: Any) -> OAMatcherConfig:
        """Copy with whole sections or ``section__key=value`` overrides replaced."""
        return config_replace(self, **overrides)


def config_from_dict(cls: type, d: dict[str, Any], prefix: str = "") -> Any:
    """Build the frozen dataclass ``cls`` from a nested dict (inverse of asdict).

    Sections are fields whose default factory is a dataclass; lists become
    tuples. An unknown key raises ``KeyError`` naming its dotted path.
    """
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for name, value in d.items():
        if name not in fields:
            raise KeyError(f"unknown config key '{prefix}{name}'")
        sub = fields[name].default_factory
        if isinstance(value, dict) and dataclasses.is_dataclass(sub):
            kwargs[name] = config_from_dict(sub, value, f"{prefix}{name}.")
        elif dataclasses.is_dataclass(sub) and not isinstance(value, sub):
            raise TypeError(f"config section '{prefix}{name}' is {value!r}, not a dict")
        else:
            kwargs[name] = tuple(value) if isinstance(value, list) else value
    return cls(**kwargs)


def config_replace(conf: Any, **overrides: Any) -> Any:
    """Copy of a frozen config with ``key=value`` or ``section__key=value`` set."""
    out = conf
    for key, value in overrides.items():
        if "__" in key:
            sec, sub = key.split("__", 1)
            value = dataclasses.replace(getattr(out, sec), **{sub: value})
            key = sec
        out = dataclasses.replace(out, **{key: value})
    return out


def paper() -> OAMatcherConfig:
    """Exactly the dimensions of the paper's Implementation Details."""
    return OAMatcherConfig()


def small() -> OAMatcherConfig:
    """A CPU-friendly preset: same structure, about a quarter of the compute."""
    return OAMatcherConfig(
        backbone=BackboneConfig(initial_dim=64, block_dims=(64, 96, 128)),
        transformer=TransformerConfig(nhead=4),
    )


PRESETS = {"paper": paper, "small": small}


def preset(name: str) -> OAMatcherConfig:
    """A fresh config for the preset ``name``."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset '{name}'; choose one of {sorted(PRESETS)}")
    return PRESETS[name]()
