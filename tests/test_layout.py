"""The tree's layering: what serves imports nothing of the tools, the library nothing of the services."""

from __future__ import annotations

import ast
import json
import os
import pkgutil
import re
import subprocess
import sys
from pathlib import Path

import pytest

import onepose

REPO = Path(__file__).resolve().parents[1]
LIBRARY = Path(onepose.__file__).parent
TOOL_MODULES = ("onepose.synthetic", "onepose.training", "onepose.evaluation")
TOOL_PACKAGES = ("pyrender", "OpenGL", "trimesh", "matplotlib", "skimage")
SERVICE_PACKAGES = ("grpc", "redis", "rq", "boto3", "botocore", "prometheus_client", "services")


def modules_after_import(*modules: str) -> list[str]:
    """sys.modules of a fresh interpreter after importing `modules`."""
    code = "import importlib, json, sys\n"
    code += "".join(f"importlib.import_module({m!r})\n" for m in modules)
    code += "print(json.dumps(sorted(sys.modules)))"
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True, timeout=120
    )
    return json.loads(out.stdout)


def is_under(name: str, roots: tuple[str, ...]) -> bool:
    return any(name == r or name.startswith(r + ".") for r in roots)


# what `python -m services.mapper | services.mapper.worker | services.localizer` import
# (their __main__ serves)
@pytest.mark.parametrize(
    "entry",
    ["services.mapper.server", "services.mapper.jobs", "services.mapper.worker", "services.localizer.server"],
)
def test_service_entry_points_import_no_tool(entry):
    pytest.importorskip("grpc")
    loaded = modules_after_import(entry)
    assert not [m for m in loaded if is_under(m, TOOL_MODULES + TOOL_PACKAGES)]


def runtime_modules() -> list[str]:
    names = []
    for info in pkgutil.walk_packages([str(LIBRARY)], "onepose."):
        if not is_under(info.name, TOOL_MODULES):
            names.append(info.name)
    return names


def test_runtime_library_imports_no_service_or_tool_package():
    loaded = modules_after_import(*runtime_modules())
    assert not [m for m in loaded if is_under(m, SERVICE_PACKAGES + TOOL_PACKAGES)]


def test_whole_library_imports_no_service_package():
    every = [info.name for info in pkgutil.walk_packages([str(LIBRARY)], "onepose.")]
    loaded = modules_after_import(*every)
    assert not [m for m in loaded if is_under(m, SERVICE_PACKAGES)]


def test_importing_the_renderer_changes_no_environment_variable():
    # cv2 sets LD_LIBRARY_PATH when first imported: take the snapshot after it
    code = (
        "import os, cv2; before = dict(os.environ); "
        "import onepose.synthetic.render; print(dict(os.environ) == before)"
    )
    env = {k: v for k, v in os.environ.items() if k != "PYOPENGL_PLATFORM"}  # unset, as on a fresh machine
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == "True"


def test_mapper_and_localizer_never_import_each_other():
    for package, other in (("mapper", "localizer"), ("localizer", "mapper")):
        for path in (REPO / "services" / package).glob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.ImportFrom) and node.module:
                    assert not node.module.startswith(f"services.{other}"), path
                    assert not (node.level and node.module.startswith(other)), path


def packages() -> list[Path]:
    return sorted(p.parent for p in LIBRARY.rglob("__init__.py") if "__pycache__" not in p.parts)


def test_every_package_says_its_purpose_in_one_line():
    for package in packages():
        doc = ast.get_docstring(ast.parse((package / "__init__.py").read_text()))
        assert doc, f"{package.relative_to(REPO)} has no docstring"
        assert "\n" not in doc.split("\n\n")[0].strip(), f"{package.relative_to(REPO)}: purpose not one line"


def test_readme_module_table_lists_every_package():
    readme = (REPO / "README.md").read_text()
    table = readme[readme.index("## Pipeline") :]
    listed = set(re.findall(r"^\| `([a-z_/]+)/` \|", table, re.MULTILINE))
    tree = {str(p.relative_to(LIBRARY)) for p in packages() if p != LIBRARY}
    assert listed == tree
