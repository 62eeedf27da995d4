"""Training OAMatcher as the paper does, on one CPU process or on GPUs via torchrun.

- ``config``: frozen dataclasses (losses, optimiser/schedule, data, trainer), presets.
- ``groundtruth``: coarse GT from depth + K + poses or a homography (LoFTR's mutual
  nearest neighbours, DESIGN.md pixel convention), warps of arbitrary points.
- ``mlws``: Match Labels Weight Strategy, the label confidences G_lc.
- ``losses``: L_e, L_a, L_o, L_c and their weighted total.
- ``datasets``: homography pairs from photos, MegaDepth scene-info pairs, synthetic
  depth pairs, pairs of any COLMAP reconstruction (densified, cross-checked depth).
- ``optim``: AdamW, warm-up + step decay, precision modes (fp32 / bf16).
- ``trainer``: the step, checkpoints, validation, logs, DDP; ``run``: one call that
  builds everything from a config (used by the CLI and ``pipelines/train_*.py``).
- ``campaign``: phases resumable from one state file, the next generation's
  schedule and the rule that decides whether a generation ships.
- ``benchmark``: the training-step timing used to choose the CPU recipe.
"""
