"""Default run: multi-agent ADAPT (adaptive head, scene frame) on the embedded synthetic
traffic scenes, sized to train in about 5 minutes on 2 CPU cores.

    adapt-jax train                                   # this config, workdir runs/synthetic
    adapt-jax train --set train.num_steps=200         # shorter
"""
from adapt_jax.config import Config, DataConfig, TrainConfig
from adapt_jax.model.adapt import ModelConfig


def config() -> Config:
    return Config(
        model=ModelConfig(hidden=64, num_heads=4, depth=2, subgraph_depth=3, head="adaptive"),
        data=DataConfig(
            format="synthetic",
            frame="scene",
            num_train=2000,
            num_val=200,
            synthetic_seed=0,
            agent_buckets=(32,),
            lane_buckets=(128,),
        ),
        train=TrainConfig(
            batch_size=16,
            learning_rate=1e-3,
            num_steps=1000,
            multi_agent=True,
            log_every=25,
            eval_every=250,
            eval_batches=4,
            checkpoint_every=250,
            keep_last=2,
        ),
    )
