"""The map-free MLP baseline (``hdgt_jax/model/baselines.py``) on the default data.

  python train.py --workdir W --config configs/mlp_baseline.py
  python evaluate.py --workdir W --baseline mlp

An MLP over each target's own 10-step history predicts K = 6 modes; it trains with the same
loop, losses and schedule as HDGT. For another dataset override the data section as for the
HDGT configs (e.g. ``--config.data.dataset=interaction --config.data.data_dir=DIR``).
"""

import ml_collections

from configs import default


def get_config() -> ml_collections.ConfigDict:
    config = default.get_config()
    # The model section names the model; its other fields are MLPBaseline's arguments.
    config.model = ml_collections.ConfigDict(
        dict(name="mlp", hidden=128, num_layers=3, num_modes=6)
    )
    return config
