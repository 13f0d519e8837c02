"""INTERACTION (multi-agent, scene frame, adaptive head, lr 2e-4), the paper's recipe.

Data: the track files under $ADAPT_DATA_DIR/interaction/recorded_trackfiles (default
../shared/data next to the repository), cut into cases of 10 observed + 30 future frames;
validation is the reader's file split (data.val_fraction of the recordings of each scene).

    adapt-jax train --config interaction --set data.path=/data/INTERACTION/recorded_trackfiles
"""
import os
from pathlib import Path

from adapt_jax.config import Config, DataConfig, TrainConfig
from adapt_jax.model.adapt import ModelConfig

DATA = Path(os.environ.get("ADAPT_DATA_DIR", Path(__file__).resolve().parents[2] / "shared" / "data"))


def config() -> Config:
    return Config(
        model=ModelConfig(head="adaptive", num_future=30, input_columns="official"),
        data=DataConfig(
            format="interaction",
            path=str(DATA / "interaction" / "recorded_trackfiles"),
            load_options={"num_observed": 10, "num_future": 30, "stride": 10},
            frame="scene",
            val_fraction=0.2,
            cache_dir="runs/cache",
        ),
        train=TrainConfig(
            batch_size=64,
            learning_rate=2e-4,
            num_steps=60000,
            multi_agent=True,
            eval_every=2000,
            eval_batches=50,
            checkpoint_every=2000,
        ),
    )
