"""The paper's text: context-aware cost weights from the ego encoding, a learned collision
weight, 5 latent interaction features, multi-axis attention, alpha = 0.1 on the IRL loss.
    python -m train.train --config configs/paper.py --data DIR --workdir runs/paper
"""
from dtpp_jax.config import Config, LossConfig, ModelConfig, OptimConfig


def get_config() -> Config:
    return Config(
        name="paper",
        model=ModelConfig(cost_weights="context", num_latent_features=5,
                          learned_collision_weight=True, axis_attention=True),
        loss=LossConfig(stage2_weight=0.2, irl_weight=0.1, aux_weight=0.1, cost_weight_reg=0.01),
        optim=OptimConfig(learning_rate=1e-4, decay_start_epochs=10, decay_every_epochs=2,
                          epochs=20, batch_size=16),
    )
