"""OAMatcher in pure PyTorch: one module per block of the paper.

- ``backbone.ResNetFPN``: ResNet18-FPN feature extractor (LoFTR ResNetFPN_8_2).
- ``transformer``: ``TransformerEncoderLayer`` (TEL), ``InterleavedTransformer``
  (EITM, OATM, the refinement windows).
- ``overlap``: dual-softmax, ``OverlapAreaPrediction`` (OAPM).
- ``coarse.MatchesProposal`` (MPB), ``refinement.MatchRefinement`` (MRB).
- ``oamatcher.OAMatcher``: the network; ``checkpoint``: save / load.
"""

from .config import OAMatcherConfig, paper, preset, small
from .oamatcher import OAMatcher

__all__ = ["OAMatcher", "OAMatcherConfig", "paper", "preset", "small"]
