"""The settings: one config module reads them, README.md and the deploy files name only real ones."""

from __future__ import annotations

import ast
import re
from dataclasses import fields
from pathlib import Path

import pytest

from services.common.config import ClientConfig, ServiceConfig, settings_table

REPO = Path(__file__).resolve().parents[2]
CONFIGS = (ServiceConfig, ClientConfig)
SETTINGS = {f.metadata["env"]: (cls, f) for cls in CONFIGS for f in fields(cls)}
# a test value per field type (annotations are strings under `from __future__ import annotations`)
SAMPLES = {
    "str": ("x", "x"),
    "int": ("7", 7),
    "float": ("7.5", 7.5),
    "tuple[str, ...]": (" a, b,", ("a", "b")),
}


@pytest.fixture
def clean_env(monkeypatch):
    for env in SETTINGS:
        monkeypatch.delenv(env, raising=False)
    return monkeypatch


def test_every_field_is_a_described_onepose_variable():
    assert len(SETTINGS) == sum(len(fields(cls)) for cls in CONFIGS), "one variable per field"
    for env, (_, f) in SETTINGS.items():
        assert env.startswith("ONEPOSE_") and f.metadata["meaning"], env
        assert f.type in SAMPLES, f"{env}: no sample value for {f.type}"


@pytest.mark.parametrize("env", sorted(SETTINGS))
def test_each_variable_sets_its_field_and_empty_means_unset(clean_env, env):
    cls, f = SETTINGS[env]
    default = getattr(cls(), f.name)
    text, value = SAMPLES[f.type]
    clean_env.setenv(env, text)
    assert getattr(cls(), f.name) == value
    clean_env.setenv(env, "")
    assert getattr(cls(), f.name) == default


def test_a_blank_job_allow_list_is_the_default(clean_env):
    clean_env.setenv("ONEPOSE_JOB_MODULES", " , ")  # nothing usable: the default, not an empty allow-list
    assert ServiceConfig().job_modules == ("services.",)


def _env_reads(tree: ast.AST) -> list[tuple[int, str]]:
    """(line, key) of os.environ[...] / os.environ.get(...) / os.getenv(...) / `... in os.environ` whose key
    is an ONEPOSE_ literal or not a literal at all (a name could hold an ONEPOSE_ one)."""

    def is_environ(node: ast.AST) -> bool:
        return (isinstance(node, ast.Attribute) and node.attr == "environ") or (
            isinstance(node, ast.Name) and node.id == "environ"
        )

    keys: list[ast.AST] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Subscript) and is_environ(node.value):
            keys.append(node.slice)
        elif isinstance(node, ast.Call) and node.args:
            func = node.func
            name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", "")
            if name == "getenv" or (isinstance(func, ast.Attribute) and is_environ(func.value)):
                keys.append(node.args[0])
        elif isinstance(node, ast.Compare) and any(is_environ(c) for c in node.comparators):
            keys.append(node.left)
    return [
        (key.lineno, ast.unparse(key))
        for key in keys
        if not (isinstance(key, ast.Constant) and isinstance(key.value, str))
        or key.value.startswith("ONEPOSE_")
    ]


def test_only_the_config_module_reads_onepose_variables():
    config = REPO / "services" / "common" / "config.py"
    offenders = []
    for path in sorted((REPO / "services").rglob("*.py")):
        if path == config or "_proto" in path.parts:
            continue
        offenders += [
            f"{path.relative_to(REPO)}:{line}: {key}" for line, key in _env_reads(ast.parse(path.read_text()))
        ]
    assert not offenders, "read these through ServiceConfig / ClientConfig:\n" + "\n".join(offenders)


def test_the_env_read_check_catches_reads():
    code = 'import os\nK = "ONEPOSE_X"\nos.environ.get("ONEPOSE_A")\nos.environ[K]\nos.getenv("ONEPOSE_B")\n'
    code += '"ONEPOSE_C" in os.environ\nos.environ.get("HOME")\ndict(os.environ)\n'
    assert [line for line, _ in _env_reads(ast.parse(code))] == [3, 4, 5, 6]


def test_readme_holds_the_generated_settings_table():
    readme = (REPO / "README.md").read_text()
    assert settings_table() in readme, "regenerate it: .venv/bin/python -m services.common.config --markdown"
    # no second, stale copy of a row
    for env in SETTINGS:
        assert len(re.findall(rf"^\| `{env}` \|", readme, re.M)) == 1, env


# Named in the docs and deploy files but read by no service: the compose file's image tag, the tests' data.
NOT_SETTINGS = {"ONEPOSE_IMAGE", "ONEPOSE_SHARED_DATA"}


def test_docs_and_deploy_files_name_only_real_settings():
    files = [REPO / "README.md", REPO / "docker-compose.yml", *sorted((REPO / "deploy").rglob("*"))]
    for path in files:
        if path.is_file():
            names = set(re.findall(r"ONEPOSE_[A-Z0-9_]*[A-Z0-9]", path.read_text()))
            unknown = names - set(SETTINGS) - NOT_SETTINGS
            assert not unknown, f"{path.relative_to(REPO)} names unknown variables {unknown}"
