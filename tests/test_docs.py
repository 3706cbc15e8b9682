"""The documentation cannot rot: every exported name is in the API reference, every page is in the site's table of
contents, the README stays one screen's worth, and the Python snippets of the README and the getting-started page
run as written."""

import importlib
import re
from pathlib import Path

import numpy as np
import pytest

import softshape_jax as ss

ROOT = Path(__file__).parents[1]
DOCS = ROOT / "docs"
STAGES = ("io", "model", "geometry", "camera", "extraction", "solve", "prior", "reconstruction", "video", "calibration",
          "evaluation", "learning", "simulation", "bench")


def python_blocks(path: Path) -> list[str]:
    """The ```python code blocks of a markdown file."""
    return re.findall(r"```python\n(.*?)```", path.read_text(encoding="utf-8"), flags=re.S)


def test_every_exported_name_is_in_the_api_reference():
    reference = (DOCS / "api.md").read_text(encoding="utf-8")
    missing = [name for name in ss.__all__ if not re.search(rf":: softshape_jax\.{re.escape(name)}\b", reference)]
    assert not missing, missing
    for stage in STAGES:  # (automodule documents a stage's __all__)
        assert f".. automodule:: softshape_jax.{stage}\n   :members:" in reference, stage
        assert importlib.import_module(f"softshape_jax.{stage}").__all__


def test_every_page_is_in_the_table_of_contents_and_every_link_resolves():
    index = (DOCS / "index.md").read_text(encoding="utf-8")
    listed = set(re.findall(r"^([a-z][\w/-]*)$", index, flags=re.M))
    pages = {p.relative_to(DOCS).with_suffix("").as_posix() for p in DOCS.rglob("*.md")
             if "_build" not in p.parts and p.name != "index.md"}
    assert pages <= listed, pages - listed
    for page in [*DOCS.rglob("*.md"), ROOT / "README.md"]:
        if "_build" in page.parts:
            continue
        for target in re.findall(r"\]\(([^)#:]+\.(?:md|png))(?:#[^)]*)?\)", page.read_text(encoding="utf-8")):
            assert (page.parent / target).is_file(), (page, target)


def test_the_readme_fits_a_screen_and_starts_with_the_two_commands():
    lines = (ROOT / "README.md").read_text(encoding="utf-8").splitlines()
    assert len(lines) <= 200
    fence = lines.index("```bash")
    assert lines[fence + 1].startswith("pip install -e . && softshape demo")
    assert lines[fence + 2].startswith('pip install -e ".[test]" && python -m pytest')


@pytest.mark.parametrize("page", ["README.md", "docs/getting-started.md"])
def test_the_quickstart_runs_as_written(page, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # (it writes results.json)
    code, = python_blocks(ROOT / page)
    namespace: dict = {}
    exec(compile(code, page, "exec"), namespace)
    result = namespace["result"]
    assert all(word == "converged" for word in result.status_names)
    assert np.asarray(result.tip_pose).shape == (16, 4, 4) and (tmp_path / "results.json").is_file()
