"""Waymo Open Motion (Scenario TFRecords): 11 observed -> 80 future steps at 10 Hz, 6 layers.

  python train.py --workdir W --config configs/waymo.py --config.data.data_dir=DIR

DIR holds ``training/``, ``validation/`` and ``testing/`` folders of ``*.tfrecord*`` files
(``hdgt_jax/data/datasets/waymo.py``; per-file record indexes are kept next to the graph cache).
The paper's model: hidden 128, 6 layers. Padding: see the coverage table in the README.
"""

import ml_collections

from configs import default


def get_config() -> ml_collections.ConfigDict:
    config = default.get_config()
    config.data.dataset = "waymo"
    config.data.num_train_scenes = 0
    config.data.num_val_scenes = 0
    config.data.num_test_scenes = 0
    config.data.max_agents = 128
    config.data.max_targets = 8  # tracks_to_predict: at most 8 per scenario
    config.data.max_lanes = 256
    config.data.max_signs = 160
    # Real scenes are dense (fixtures: ~110 lane pieces within an agent's radius at speed):
    # each agent keeps its nearest 32 lane / 16 sign pieces (coverage table in the README).
    config.data.max_in_edges.agent2agent = 32
    config.data.max_in_edges.lane2agent = 32
    config.data.max_in_edges.sign2agent = 16
    config.data.max_in_edges.agent2lane = 16
    config.data.max_in_edges.agent2sign = 8
    config.data.max_in_edges.lane_next = 3  # lanes that fork into three
    config.data.max_in_edges.lane_prev = 3
    config.data.max_in_edges.lane_left = 3
    config.data.max_in_edges.lane_right = 3
    config.model.hidden = 128
    config.model.num_layers = 6
    # "auto": bfloat16 operands with float32 accumulation on GPUs, TPUs and AMX CPUs, float32
    # on other CPUs, where it is faster (README "The model"); or name one.
    config.model.matmul_dtype = "auto"
    config.train.batch_size = 16
    config.train.num_epochs = 30
    config.train.eval_every = 5000
    config.train.checkpoint_every = 5000
    return config
