"""`python -m adapt_jax ...` is the `adapt-jax` command line."""
from adapt_jax.cli import main

if __name__ == "__main__":
    main()
