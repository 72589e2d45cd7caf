"""A smaller paper-style model that trains to a useful planner on 2 CPU cores in < 1 hour.
    python -m train.train --config configs/cpu.py --data DIR --workdir runs/cpu
"""
from dtpp_jax.config import Config, LossConfig, ModelConfig, OptimConfig


def get_config() -> Config:
    return Config(
        name="cpu",
        model=ModelConfig(dim=128, num_heads=4, encoder_layers=2, ff_dim=512,
                          cost_weights="context", num_latent_features=5,
                          learned_collision_weight=True, axis_attention=False,
                          interaction_dim=128,
                          # bf16 matmuls (f32 accumulation, f32 params and losses) where the
                          # CPU runs them faster (AMX), else f32: dtpp_jax.model.kernels.auto.
                          compute_dtype="auto", kernels="auto"),
        loss=LossConfig(stage2_weight=0.2, irl_weight=0.5, aux_weight=0.1, cost_weight_reg=0.01),
        optim=OptimConfig(learning_rate=5e-4, decay_start_epochs=0, decay_every_epochs=5,
                          epochs=30, batch_size=16),
    )
