import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))  # tests/scenes.py helpers

# The fast tier (`python -m pytest -m "not slow" -n 2`, a few minutes on 2 cores) leaves out
# the end-to-end runs (marked in their files) and these: modules that compile many model
# variants, and single tests of several seconds each.
SLOW_MODULES = {
    "test_analysis.py",
    "test_experiments.py",
    "test_fast_paths.py",
    "test_interaction_stream_shapes.py",
    "test_interop_official.py",
    "test_kernels.py",
    "test_model.py",
    "test_parity_torch.py",
    "test_robustness_cli.py",
    "test_robustness_limits.py",
    "test_testing_kit.py",
    "test_train_microbatch.py",
}
SLOW_TESTS = {
    "test_data_interaction.py::test_every_real_track_file_loads",
    "test_init.py::test_every_linear_layer_is_uniform_within_one_over_sqrt_fan_in",
    "test_metrics.py::test_numpy_and_jax_agree",
    "test_readme_examples.py::test_dynamic_head_example",
    "test_readme_examples.py::test_load_predict_plot_example",
    "test_robustness_untrusted.py::test_training_checkpoint_of_another_model_is_refused_on_resume",
    "test_train.py::test_resume_refuses_a_different_config",
    "test_train.py::test_train_step_metrics_and_the_non_finite_guard",
}


def pytest_collection_modifyitems(config, items):
    for item in items:
        name = Path(str(item.fspath)).name
        test = f"{name}::{item.originalname or item.name}"
        if name in SLOW_MODULES or test in SLOW_TESTS:
            item.add_marker(pytest.mark.slow)


@pytest.fixture(scope="session")
def cpu_kernels():
    """`adapt_jax.kernels`, built once per test session (not at collection); the test is
    skipped where they cannot run, with the reason."""
    from adapt_jax import kernels

    reason = kernels.status()
    if reason is not None:
        pytest.skip(f"the C++ kernels cannot run here: {reason}")
    return kernels
