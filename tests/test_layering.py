"""The layout is a picture of the pipeline: each stage imports only stages before it (at module level or inside a
function; type-only imports under ``TYPE_CHECKING`` aside), so no stage reaches for a later one."""

import ast
from pathlib import Path

PACKAGE = Path(__file__).parents[1] / "softshape_jax"
ORDER = ("geometry", "camera", "extraction", "solve", "model", "io", "prior", "reconstruction", "video", "calibration",
         "simulation",
         "evaluation", "learning", "bench")
"""The stages in pipeline order (docs/design.md)."""


def _imported_stages(path: Path, stage: str) -> set[str]:
    """The other stages that a module of ``stage`` imports, outside ``if TYPE_CHECKING:`` blocks."""
    found: set[str] = set()
    top = len(path.relative_to(PACKAGE).parts)  # (a relative import of this level names the package's modules)

    class Imports(ast.NodeVisitor):
        def visit_If(self, node):
            if not (isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING"):
                self.generic_visit(node)

        def visit_ImportFrom(self, node):
            names = [node.module.split(".")[0]] if node.module else [alias.name for alias in node.names]
            if node.level == top or (node.level == 0 and (node.module or "").startswith("softshape_jax.")):
                names = [node.module.split(".")[1]] if node.level == 0 else names
                found.update(name for name in names if name in ORDER and name != stage)

    Imports().visit(ast.parse(path.read_text(encoding="utf-8")))
    return found


def test_every_stage_imports_only_earlier_stages():
    assert {p.name for p in PACKAGE.iterdir() if (p / "__init__.py").is_file()} == set(ORDER)
    later = {}
    for stage in ORDER:
        for path in (PACKAGE / stage).rglob("*.py"):
            wrong = {other for other in _imported_stages(path, stage) if ORDER.index(other) > ORDER.index(stage)}
            if wrong:
                later[path.relative_to(PACKAGE).as_posix()] = sorted(wrong)
    assert not later, later


def test_the_walk_sees_imports():
    """The check cannot pass vacuously: it finds the reconstruction's imports of the model, the solver, the camera
    and the extraction."""
    seen = set().union(*(_imported_stages(p, "reconstruction") for p in (PACKAGE / "reconstruction").rglob("*.py")))
    assert {"model", "solve", "camera", "extraction", "prior"} <= seen
    nested = PACKAGE / "reconstruction" / "execution" / "_memory.py"
    assert {"model", "geometry"} <= _imported_stages(nested, "reconstruction")
