"""A seconds-long configuration for tests: a few small scenes and a two-layer model."""

import ml_collections

from configs import default


def get_config() -> ml_collections.ConfigDict:
    config = default.get_config()
    config.data.num_train_scenes = 12
    config.data.num_val_scenes = 5
    config.data.num_test_scenes = 5
    config.data.shard_size = 4
    # 12 scenes build in about a second here; worker processes would take longer to start.
    config.data.num_workers = 0
    config.data.synthetic.max_agents = 8
    config.data.synthetic.max_targets = 2
    config.data.max_agents = 6
    config.data.max_targets = 2  # the generator's bound
    config.data.max_lanes = 8
    config.data.max_signs = 4
    config.data.lane_points = 4
    config.data.sign_points = 4
    for name in config.data.max_in_edges:
        config.data.max_in_edges[name] = min(config.data.max_in_edges[name], 4)
    config.model.hidden = 16
    # The shallowest depth at which every relation reaches the heads.
    config.model.num_layers = 2
    config.model.edge_source = "updated"
    config.model.num_heads = 2
    config.model.num_modes = 3
    config.train.batch_size = 4
    config.train.eval_batch_size = 4
    config.train.num_steps = 8
    config.train.log_every = 2
    config.train.eval_every = 2
    config.train.checkpoint_every = 4
    config.train.num_eval_plot_scenes = 2
    return config
