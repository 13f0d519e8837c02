"""The shipped configs, one recipe per file, each defining `config() -> Config`.

`adapt-jax train --config NAME` finds `NAME.py` here (`adapt_jax.config.resolve_config_path`);
`--config PATH` takes any file of the same form. Data paths may start with `$ADAPT_DATA_DIR`,
expanded when the data is read (`adapt_jax.config.data_dir`).
"""
