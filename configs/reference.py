"""The public code's behaviour: constant cost weights, collision x10, no axis attention.

Reference checkpoints import into this configuration (5,898,906 parameters).
    python -m train.train --config configs/reference.py --data DIR --workdir runs/reference
"""
from dtpp_jax.config import Config, LossConfig, ModelConfig, OptimConfig


def get_config() -> Config:
    return Config(
        name="reference",
        model=ModelConfig(cost_weights="constant", num_latent_features=4,
                          learned_collision_weight=False, collision_weight=10.0,
                          axis_attention=False),
        loss=LossConfig(stage2_weight=0.2, irl_weight=1.0, aux_weight=0.1, cost_weight_reg=0.01,
                        wrap_heading=False),
        optim=OptimConfig(learning_rate=2e-4, decay_start_epochs=0, decay_every_epochs=5,
                          epochs=30, batch_size=16),
    )
