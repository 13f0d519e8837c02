"""Argoverse 1 forecasting (single agent, agent frame, static head, lr 1e-4), the paper's
single-agent recipe: Adam, batch 64, x0.15 at 70 % and 90 % of the steps, scaling and
static-agent-drop augmentation.

Data: the CSVs under $ADAPT_DATA_DIR/argoverse1/forecasting (default ../shared/data next
to the repository); without HD maps the scenes have no lanes (add
`--set data.load_options.map_dir=...` when the maps are available). Validation: a
deterministic data.val_fraction of the scenes, or data.val_path.
"""
from adapt_jax.config import Config, DataConfig, TrainConfig
from adapt_jax.model.adapt import ModelConfig


def config() -> Config:
    return Config(
        model=ModelConfig(head="static", num_future=30, input_columns="official", cpu_kernels=None),
        data=DataConfig(
            format="argoverse1",
            path="$ADAPT_DATA_DIR/argoverse1/forecasting",
            frame="agent",
            val_fraction=0.1,
            cache_dir="runs/cache",
            agent_buckets=(16, 32, 64, 128),
            lane_buckets=(1, 64, 128, 256, 512),
        ),
        train=TrainConfig(
            batch_size=64,
            learning_rate=1e-4,
            num_steps=100000,
            multi_agent=False,
            eval_every=2000,
            eval_batches=50,
            checkpoint_every=2000,
        ),
    )
