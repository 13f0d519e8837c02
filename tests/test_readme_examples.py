"""The README's Python examples run as written (paths pointed at this checkout and the data)."""
from __future__ import annotations

import os
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DATA_DIR = Path(os.environ.get("ADAPT_DATA_DIR", REPO.parent / "shared" / "data")).resolve()  # the test changes folders


def _block(heading: str) -> str:
    text = (REPO / "README.md").read_text()
    section = text[text.index(heading):]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


@pytest.mark.realdata
@pytest.mark.skipif(not (DATA_DIR / "interaction").is_dir(), reason=f"no INTERACTION data under {DATA_DIR}")
def test_load_predict_plot_example(tmp_path, monkeypatch):
    code = _block("## Python: load a checkpoint").replace('"pretrained/interaction"',
                                                            repr(str(REPO / "pretrained" / "interaction")))
    code = code.replace("../shared/data/", str(DATA_DIR) + "/")
    monkeypatch.chdir(tmp_path)
    scope: dict = {}
    exec(compile(code, "README.md", "exec"), scope)
    assert scope["trajectories"].shape[-3:] == (6, 30, 2)
    assert (tmp_path / "scene.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_dynamic_head_example():
    code = _block("## Testing dynamic-weight heads")
    code = code.replace("MySceneLevelHead()", "SceneWeights()")
    from test_testing_kit import SceneWeights

    scope: dict = {"SceneWeights": SceneWeights}
    exec(compile(code, "README.md", "exec"), scope)
    assert scope["report"].failed == ["per_agent_weights", "agent_independence", "padding", "jacobian_per_agent"]
