"""Experiments built on the training and evaluation entry points (``ablations``: the paper's
ablation sweep on synthetic scenes)."""
