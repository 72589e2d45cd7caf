"""A tiny model for tests (compiles and steps in seconds).
    python -m train.train --config configs/tiny.py --data DIR --workdir runs/tiny
"""
from dtpp_jax.config import Config, ModelConfig, OptimConfig


def get_config() -> Config:
    return Config(
        name="tiny",
        model=ModelConfig(dim=32, num_heads=2, encoder_layers=1, ff_dim=64,
                          map_mlp_dims=(16, 32), ego_step_hidden=16, traj_decoder_hidden=32,
                          cost_hidden=16, interaction_dim=32, cost_weights="context",
                          num_latent_features=5, learned_collision_weight=True),
        optim=OptimConfig(learning_rate=1e-3, batch_size=4, epochs=1),
    )
