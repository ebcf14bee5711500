"""The structure docs/architecture.md promises: where gtsam, OpenCV, open3d, rerun and rosbags may be imported,
a docstring on every public module, class and function, no citation of a file the repo lacks."""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "vigraph"
# Who may import what (paths relative to the package).
ALLOWED = {
    "gtsam": ("backends/smoother/",),
    "cv2": ("frontends/", "io/images.py", "loops/"),
    "open3d": ("_open3d.py",),
    "rerun": ("viz/",),          # the optional extra 'viz'
    "rosbags": ("io/rosbag.py", "io/rosbag_write.py"),
}


def modules():
    return sorted(p for p in PACKAGE.rglob("*.py"))


def imported(tree) -> set[str]:
    names = set()
    for n in ast.walk(tree):
        if isinstance(n, ast.Import):
            names |= {a.name.split(".")[0] for a in n.names}
        elif isinstance(n, ast.ImportFrom) and n.module and n.level == 0:
            names.add(n.module.split(".")[0])
    return names


@pytest.mark.parametrize("library", sorted(ALLOWED))
def test_heavy_libraries_are_imported_only_where_allowed(library):
    offenders = []
    for p in modules():
        rel = p.relative_to(PACKAGE).as_posix()
        if library in imported(ast.parse(p.read_text())) and not rel.startswith(ALLOWED[library]):
            offenders.append(rel)
    assert not offenders, f"{library} imported outside {ALLOWED[library]}: {offenders}"


def test_every_public_module_class_and_function_has_a_docstring():
    missing = []
    for p in modules():
        tree = ast.parse(p.read_text())
        rel = p.relative_to(PACKAGE).as_posix()
        if not ast.get_docstring(tree):
            missing.append(f"{rel}: module")

        def visit(body, prefix):
            for n in body:
                if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)) and not n.name.startswith("_"):
                    if not ast.get_docstring(n):
                        missing.append(f"{rel}:{n.lineno}: {prefix}{n.name}")
                    if isinstance(n, ast.ClassDef):
                        visit(n.body, f"{prefix}{n.name}.")
        visit(tree.body, "")
    assert not missing, "no docstring: " + ", ".join(missing)


def test_code_cites_the_repos_own_documents():
    docs = PACKAGE.parent / "docs"
    assert (docs / "architecture.md").is_file()
    for p in modules():
        assert "DESIGN.md" not in p.read_text(), f"{p} cites DESIGN.md (the repo's document is docs/architecture.md)"
