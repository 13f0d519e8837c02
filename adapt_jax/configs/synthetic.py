"""Default run: multi-agent ADAPT (adaptive head, scene frame) on the embedded synthetic
traffic scenes, sized to train in about 5 minutes on 2 CPU cores.

    adapt-jax train                                   # this config, workdir runs/synthetic
    adapt-jax train --set train.num_steps=500         # a shorter run

Sizing (measured on a 2-core x86-64 CPU):
- a small model (hidden 32, one interaction round, two subgraph layers) and one padding
  bucket per dimension (16 agents, 64 lane segments), so the step compiles once;
- up to 16 vehicles per scene and lane points 4 m apart keep scenes inside that bucket;
- dropout and augmentation are off: in a run this short they only slow the fit (the
  real-data configs keep the official recipe);
- Adam at 3e-3 with the official x0.15 drops at 70 % and 90 % of the steps (with flax init,
  5e-3 ended at 0.605 x constant velocity, and 2e-3 stood at 0.613 at step 1500 against 3e-3's
  0.569);
- batch 32 for 3000 steps on 2 devices, the official (torch) initialization: minFDE_6
  2.246 m against 5.205 m for constant velocity (0.432), 5.2 minutes wall. The same run
  with 2000 steps ended at 0.532 (its learning-rate drops come earlier).
"""
from adapt_jax.config import Config, DataConfig, TrainConfig
from adapt_jax.model.adapt import ModelConfig


def config() -> Config:
    return Config(
        model=ModelConfig(hidden=32, num_heads=4, depth=1, subgraph_depth=2, head="adaptive", dropout=0.0, input_columns="official",
                          cpu_kernels=None),
        data=DataConfig(
            format="synthetic",
            frame="scene",
            load_options={"max_agents": 16, "lane_spacing": 4.0},
            num_train=4000,
            num_val=200,
            synthetic_seed=0,
            agent_buckets=(16,),
            lane_buckets=(64,),
            augment_scale=False,
            augment_drop_static=False,
        ),
        train=TrainConfig(
            batch_size=32,
            learning_rate=3e-3,
            num_steps=3000,
            multi_agent=True,
            log_every=50,
            eval_every=1000,
            eval_batches=8,
            checkpoint_every=500,
            keep_last=2,
        ),
    )
