"""Argoverse 2 motion forecasting (multi-agent, scene frame, adaptive head): 50 observed
and 60 future steps, scored agents as the benchmark marks them.

Data: $ADAPT_DATA_DIR/av2/train and av2/val (default ../shared/data next to the
repository); point data.path / data.val_path at a full release to train for real.
"""
from adapt_jax.config import Config, DataConfig, TrainConfig
from adapt_jax.model.adapt import ModelConfig


def config() -> Config:
    return Config(
        model=ModelConfig(head="adaptive", num_future=60, input_columns="official", cpu_kernels=None),
        data=DataConfig(
            format="av2",
            path="$ADAPT_DATA_DIR/av2/train",
            val_path="$ADAPT_DATA_DIR/av2/val",
            load_options={"window": "native", "scored": "file"},
            frame="scene",
            cache_dir="runs/cache",
        ),
        train=TrainConfig(
            batch_size=64,
            learning_rate=2e-4,
            num_steps=100000,
            multi_agent=True,
            eval_every=2000,
            eval_batches=50,
            checkpoint_every=2000,
        ),
    )
