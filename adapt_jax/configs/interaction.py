"""INTERACTION (multi-agent, scene frame, adaptive head): the paper's recipe.

Batch 64, Adam at 2e-4 with x0.15 at 70 % and 90 % of the steps, 36 epochs over the
training split (num_steps derived from its size when the data is read), attention dropout
0.1, static-agent drop 0.1 and scale augmentation. The C++ kernels run where the machine
allows (model.cpu_kernels=auto); gradients are accumulated over microbatches of 16 scenes.

Data: the track files under $ADAPT_DATA_DIR/interaction/recorded_trackfiles (default
../shared/data next to the repository), cut into cases of 10 observed + 30 future frames;
validation is the reader's file split (data.val_fraction of the recordings of each scene).

    adapt-jax train --config interaction --workdir runs/interaction
    adapt-jax train --config interaction --set data.path=/data/INTERACTION/recorded_trackfiles
"""
from adapt_jax.config import Config, DataConfig, TrainConfig
from adapt_jax.model.adapt import ModelConfig


def config() -> Config:
    return Config(
        model=ModelConfig(head="adaptive", num_future=30, input_columns="official", cpu_kernels=None),
        data=DataConfig(
            format="interaction",
            path="$ADAPT_DATA_DIR/interaction/recorded_trackfiles",
            load_options={"num_observed": 10, "num_future": 30, "stride": 10},
            frame="scene",
            val_fraction=0.2,
            cache_dir="runs/cache",
        ),
        train=TrainConfig(
            batch_size=64,
            microbatch_size=16,
            learning_rate=2e-4,
            num_epochs=36,
            multi_agent=True,
            log_every=50,
            eval_every=500,
            checkpoint_every=250,
        ),
    )
