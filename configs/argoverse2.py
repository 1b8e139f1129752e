"""Argoverse 2 motion forecasting: 50 observed -> 60 future steps at 10 Hz.

  python train.py --workdir W --config configs/argoverse2.py --config.data.data_dir=DIR

DIR holds ``train/``, ``val/`` and ``test/`` folders of scenario directories
(``<id>/scenario_<id>.parquet`` + ``log_map_archive_<id>.json``;
hdgt_jax/data/datasets/argoverse2.py).
Targets are the focal and scored tracks. Padding: see the coverage table in the README.
"""

import ml_collections

from configs import default


def get_config() -> ml_collections.ConfigDict:
    config = default.get_config()
    config.data.dataset = "argoverse2"
    config.data.num_train_scenes = 0
    config.data.num_val_scenes = 0
    config.data.num_test_scenes = 0
    config.data.max_agents = 64
    config.data.max_lanes = 128
    config.data.max_signs = 128  # long drivable-area outlines cut into many 20 m pieces
    config.data.max_in_edges.agent2agent = 16
    config.data.max_in_edges.lane2agent = 24
    config.data.max_in_edges.sign2agent = 16
    config.data.max_in_edges.agent2lane = 8
    config.data.max_in_edges.agent2sign = 8
    config.data.max_in_edges.lane_next = 3  # lanes that fork into three
    config.data.max_in_edges.lane_prev = 3
    # Waymo-scale scenes (110 steps, 60 future): the Waymo model of configs/waymo.py.
    config.model.hidden = 128
    config.model.num_layers = 6
    # "auto": bfloat16 operands with float32 accumulation on GPUs, TPUs and AMX CPUs, float32
    # on other CPUs, where it is faster (README "The model"); or name one.
    config.model.matmul_dtype = "auto"
    config.train.num_epochs = 30
    config.train.eval_every = 5000
    config.train.checkpoint_every = 5000
    return config
