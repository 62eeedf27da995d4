"""`oamatcher-sfm match`: what a run reads and writes, and `main`.

The matching itself is `sfm/match.py: match_folder`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from .match import MatchRunConfig, match_folder, run_shard


@dataclass(frozen=True)
class MatchJob:
    """What `oamatcher-sfm match` reads and writes."""

    images: Path
    pairs_file: Path  # `name0 name1` lines
    output: Path
    shard: str | None = None  # "I/N": match only block I of N
    merge_shards: int | None = None  # merge N shards


def main(conf: MatchRunConfig, job: MatchJob) -> int:
    """Match the pairs file of `job` (this shard of it, or merge the shards); print
    the counts."""
    shard, conf = run_shard(job.shard, job.merge_shards, conf)
    result = match_folder(
        job.images, job.pairs_file, job.output, conf, shard, job.merge_shards
    )
    print(json.dumps(result, default=str))
    return 0
