"""Run outputs as JSON: numpy values become plain JSON, a file is replaced whole."""
import json

import numpy as np
import pytest

from adapt_jax.jsonio import plain, write_json


def test_numpy_values_become_plain_json(tmp_path):
    path = tmp_path / "deep" / "eval.json"
    write_json(path, {"f": np.float32(1.5), "i": np.int64(3), "b": np.bool_(True), "a": np.arange(2)})
    assert json.loads(path.read_text()) == {"f": 1.5, "i": 3, "b": True, "a": [0, 1]}
    assert [p.name for p in path.parent.iterdir()] == ["eval.json"]  # no temporary left


def test_a_failed_write_leaves_the_old_file(tmp_path):
    path = tmp_path / "eval.json"
    write_json(path, {"minFDE_6": 1.0})
    with pytest.raises(TypeError, match="not JSON serializable: object"):
        write_json(path, {"minFDE_6": object()})
    assert json.loads(path.read_text()) == {"minFDE_6": 1.0}
    with pytest.raises(TypeError):
        plain({1, 2})
