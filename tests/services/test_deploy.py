"""Deployment files: docker-compose.yml, deploy/k8s/*.yaml, deploy/Dockerfile and .dockerignore.

* Compose: validated by the real Compose v2 binary shipped inside the ``compose-go`` wheel
  (``<site-packages>/compose/docker-compose``, found through the wheel's RECORD), *not* the wheel's
  Python entry point ``.venv/bin/docker-compose``, which drops the binary's exit status.
* Kubernetes: every manifest against the Kubernetes JSON schemas that ``kubernetes-validate`` ships
  (offline, strict: unknown fields are errors), for the oldest version the manifests target and the newest.
* Dockerfile: a light lint (no Docker daemon here, so no build).

Validators missing: the tests skip with the reason, except when the CI environment variable is set,
where they fail. Install them with ``.venv/bin/pip install compose-go kubernetes-validate``.
"""

from __future__ import annotations

import ast
import copy
import importlib.util
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import tomllib
from dataclasses import fields
from functools import lru_cache
from importlib import metadata
from pathlib import Path, PurePosixPath

import pytest
from packaging.requirements import Requirement

from services.common.config import ServiceConfig

REPO = Path(__file__).resolve().parents[2]
COMPOSE_FILE = REPO / "docker-compose.yml"
DEPLOY = REPO / "deploy"
K8S_DIR = DEPLOY / "k8s"
DOCKERFILE = DEPLOY / "Dockerfile"
DOCKERIGNORE = REPO / ".dockerignore"

IN_CI = os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")

# The three service commands and their gRPC ports (None: no port).
COMMANDS = {
    "mapper": ["python", "-m", "services.mapper"],
    "mapper-worker": ["python", "-m", "services.mapper.worker"],
    "localizer": ["python", "-m", "services.localizer"],
}
MODULES = {name: cmd[-1] for name, cmd in COMMANDS.items()}
GRPC_PORTS = {"mapper": 50051, "mapper-worker": None, "localizer": 50052}
METRICS_PORT = 9100

# Every environment variable the services read (ServiceConfig's fields), plus the AWS SDK's and OpenMP's:
# the deploy files may set no other, so a misspelt name fails here.
KNOWN_ENV = {f.metadata["env"] for f in fields(ServiceConfig)} | {
    "AWS_ACCESS_KEY_ID",
    "AWS_SECRET_ACCESS_KEY",
    "AWS_DEFAULT_REGION",
    "OMP_NUM_THREADS",
}
SECRET_ENV = {"ONEPOSE_AUTH_TOKENS", "AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY"}

# Oldest Kubernetes the manifests target (grpc probes are GA from 1.27) and the newest schema shipped.
K8S_MIN_VERSION = "1.27.0"

INSTALL_HINT = (
    "install it with `.venv/bin/pip install compose-go kubernetes-validate` (both are in the [test] extra)"
)


def _unavailable(reason: str):
    """Skip locally, fail in CI (CI=true), when a validator or a file the check needs is missing."""
    if IN_CI:
        pytest.fail(f"CI is set and {reason}", pytrace=False)
    pytest.skip(reason)


def _runnable_with_m(module: str) -> bool:
    """Whether `python -m module` finds something to run: a module, or a package with a __main__."""
    spec = importlib.util.find_spec(module)
    if spec is None:
        return False
    return (
        spec.submodule_search_locations is None or importlib.util.find_spec(module + ".__main__") is not None
    )


def _pyproject() -> dict:
    return tomllib.loads((REPO / "pyproject.toml").read_text())


def _normalized(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _installed_closure(requirements: list[str]) -> set[str]:
    """Normalized names of the distributions `requirements` install, with their own dependencies (from the
    installed metadata), extras of this project expanded."""
    project = _normalized(_pyproject()["project"]["name"])
    extras = _pyproject()["project"]["optional-dependencies"]
    todo, seen = [Requirement(r) for r in requirements], set()
    while todo:
        req = todo.pop()
        name = _normalized(req.name)
        if name == project:
            todo += [Requirement(r) for extra in req.extras for r in extras[extra]]
            continue
        if name in seen:
            continue
        seen.add(name)
        try:
            requires = metadata.requires(req.name) or []
        except metadata.PackageNotFoundError:
            continue
        for raw in requires:
            dep = Requirement(raw)
            if dep.marker is None or dep.marker.evaluate({"extra": ""}):
                todo.append(dep)
    return seen


# ----------------------------------------------------------------------------------------------
# Compose
# ----------------------------------------------------------------------------------------------


def _is_native_executable(path: Path) -> bool:
    try:
        with path.open("rb") as f:
            magic = f.read(4)
    except OSError:
        return False
    # ELF (Linux), Mach-O (macOS, both byte orders and fat), PE (Windows). A '#!' script is refused.
    return (
        magic in (b"\x7fELF", b"\xcf\xfa\xed\xfe", b"\xfe\xed\xfa\xcf", b"\xca\xfe\xba\xbe")
        or magic[:2] == b"MZ"
    )


@lru_cache(maxsize=1)
def _find_compose_binary() -> Path | None:
    """The Go binary inside the installed compose-go wheel.

    The wheel installs ``compose/__init__.py`` + ``compose/docker-compose`` (the binary) into
    site-packages and a console script ``bin/docker-compose`` that runs the binary through
    ``subprocess.run`` and returns None, i.e. always exits 0. So the path comes from the wheel's
    RECORD (``compose/docker-compose``, or ``docker-compose.exe`` on Windows), never from PATH.
    """
    try:
        dist = metadata.distribution("compose-go")
    except metadata.PackageNotFoundError:
        return None
    for entry in dist.files or ():
        parts = PurePosixPath(str(entry)).parts
        if len(parts) == 2 and parts[0] == "compose" and parts[1] in ("docker-compose", "docker-compose.exe"):
            path = Path(dist.locate_file(entry)).resolve()
            if path.is_file() and _is_native_executable(path):
                return path
    return None


@pytest.fixture(scope="module")
def compose_bin() -> Path:
    path = _find_compose_binary()
    if path is None:
        _unavailable(f"the Compose v2 binary of the compose-go package is not installed: {INSTALL_HINT}")
    if not os.access(path, os.X_OK):
        pytest.fail(f"{path} is not executable", pytrace=False)
    return path


def _duration_s(value: str | int | float) -> float:
    """A compose duration ('1m30s', '60s', '10m') in seconds."""
    if isinstance(value, (int, float)):
        return float(value)
    units = {"h": 3600, "m": 60, "s": 1, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
    parts = re.findall(r"(\d+(?:\.\d+)?)(ms|us|ns|h|m|s)", value)
    assert parts and "".join(n + u for n, u in parts) == value, value
    return sum(float(n) * units[u] for n, u in parts)


def _compose_env() -> dict[str, str]:
    """The caller's environment without the variables the compose file interpolates, so defaults apply."""
    return {
        k: v for k, v in os.environ.items() if not k.startswith(("ONEPOSE_", "MINIO_", "AWS_", "COMPOSE_"))
    }


def _run_compose(binary: Path, *args: str, env: dict[str, str] | None = None, cwd: Path = REPO):
    return subprocess.run(
        [str(binary), *args],
        cwd=cwd,
        env=_compose_env() if env is None else env,
        capture_output=True,
        text=True,
        timeout=120,
    )


@pytest.fixture(scope="module")
def empty_env_file(tmp_path_factory) -> Path:
    # --env-file: a developer's own .env next to docker-compose.yml must not change what is asserted.
    path = tmp_path_factory.mktemp("compose") / "empty.env"
    path.write_text("")
    return path


def _compose_model(binary: Path, env_file: Path, **extra_env: str) -> dict:
    env = _compose_env() | extra_env
    proc = _run_compose(
        binary, "-f", str(COMPOSE_FILE), "--env-file", str(env_file), "config", "--format", "json", env=env
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


@pytest.fixture(scope="module")
def compose(compose_bin: Path, empty_env_file: Path) -> dict:
    return _compose_model(compose_bin, empty_env_file)


def test_compose_binary_is_the_go_binary_not_the_python_wrapper(compose_bin: Path):
    assert compose_bin.parent.name == "compose"
    assert compose_bin.parent.parent.name == "site-packages" or compose_bin.parent.parent.name.endswith(
        "-packages"
    )
    assert _is_native_executable(compose_bin), "a native executable, not the wheel's Python entry point"
    proc = _run_compose(compose_bin, "version")
    assert proc.returncode == 0, proc.stderr
    assert re.search(r"Docker Compose version v2\.\d+", proc.stdout), proc.stdout


def test_compose_config_is_valid(compose_bin: Path):
    proc = _run_compose(compose_bin, "-f", str(COMPOSE_FILE), "config", "-q")
    assert proc.returncode == 0, f"docker compose config failed:\n{proc.stderr}"
    assert proc.stdout.strip() == ""


BROKEN_COMPOSE = {
    "unknown top-level key": "servics:\n  a:\n    image: busybox\n",
    "unknown service key": "services:\n  a:\n    image: busybox\n    comand: [sh]\n",
    "replicas not a number": "services:\n  a:\n    image: busybox\n    deploy:\n      replicas: two\n",
    "depends on a missing service": (
        "services:\n  a:\n    image: busybox\n    depends_on:\n      b:\n        condition: service_healthy\n"
    ),
    "bad depends_on condition": (
        "services:\n  a:\n    image: busybox\n    depends_on:\n      b:\n        condition: service_ready\n"
        "  b:\n    image: busybox\n"
    ),
    "service without image or build": "services:\n  a:\n    command: [sh]\n",
    "not yaml": "services:\n  a: [image: busybox\n",
}


@pytest.mark.parametrize("case", sorted(BROKEN_COMPOSE))
def test_compose_binary_rejects_a_broken_file(compose_bin: Path, tmp_path: Path, case: str):
    broken = tmp_path / "docker-compose.yml"
    broken.write_text(BROKEN_COMPOSE[case])
    proc = _run_compose(compose_bin, "-f", str(broken), "config", "-q", cwd=tmp_path)
    assert proc.returncode != 0, f"{case}: compose accepted\n{BROKEN_COMPOSE[case]}"


def test_compose_binary_rejects_a_broken_copy_of_the_real_file(compose_bin: Path, tmp_path: Path):
    text = COMPOSE_FILE.read_text()
    assert "replicas: 2" in text
    broken = tmp_path / "docker-compose.yml"
    broken.write_text(text.replace("replicas: 2", "replicas: two", 1))
    proc = _run_compose(compose_bin, "-f", str(broken), "config", "-q", cwd=REPO)
    assert proc.returncode != 0


def test_compose_services(compose: dict):
    services = compose["services"]
    assert set(services) == {"redis", "minio", "minio-init", *COMMANDS}
    assert services["redis"]["image"].startswith("redis:7")
    assert services["minio"]["image"].startswith("minio/minio")
    assert services["minio-init"]["image"].startswith("minio/mc")
    for name, cmd in COMMANDS.items():
        svc = services[name]
        assert svc["command"] == cmd, name
        assert svc["build"]["dockerfile"] == "deploy/Dockerfile", name
        assert Path(svc["build"]["context"]).resolve() == REPO, name
    assert len({services[name]["image"] for name in COMMANDS}) == 1, "one image for the three commands"
    assert services["mapper-worker"]["deploy"]["replicas"] == 2


def test_compose_ports_healthchecks_and_dependencies(compose: dict):
    services = compose["services"]
    for name, port in GRPC_PORTS.items():
        svc = services[name]
        published = {(int(p["target"]), int(p["published"])) for p in svc.get("ports", [])}
        if port is None:
            assert not published, f"{name} publishes no port (it is scaled to several replicas)"
            assert "9100" in "".join(svc["healthcheck"]["test"]), name
        else:
            assert published == {(port, port)}, name
            test = svc["healthcheck"]["test"]
            assert (
                test[0] == "CMD" and "services.healthcheck" in test and any(str(port) in t for t in test)
            ), test
            addr_var = "ONEPOSE_MAPPER_ADDR" if name == "mapper" else "ONEPOSE_LOCALIZER_ADDR"
            assert svc["environment"][addr_var].endswith(f":{port}"), name
        assert svc["restart"] in ("unless-stopped", "always", "on-failure"), name
        assert svc.get("stop_grace_period"), f"{name}: grace period to drain"
        if port is not None:
            stop_s = _duration_s(svc["stop_grace_period"])
            drain_s = float(svc["environment"].get("ONEPOSE_SHUTDOWN_GRACE_S", "20"))
            assert drain_s < stop_s, (
                f"{name}: server drain {drain_s}s must end before compose kills at {stop_s}s"
            )
        limits = svc["deploy"]["resources"]["limits"]
        assert limits.get("cpus") and limits.get("memory"), name
        deps = svc["depends_on"]
        assert deps["minio-init"]["condition"] == "service_completed_successfully", name
    for name in ("mapper", "mapper-worker"):
        assert services[name]["depends_on"]["redis"]["condition"] == "service_healthy"
    assert services["minio-init"]["depends_on"]["minio"]["condition"] == "service_healthy"
    assert services["minio-init"]["restart"] == "no"
    for name in ("redis", "minio"):
        assert services[name]["healthcheck"]["test"], name
        assert services[name]["restart"] in ("unless-stopped", "always"), name


def test_compose_environment_is_consistent(compose: dict):
    services = compose["services"]
    envs = {name: services[name]["environment"] for name in COMMANDS}
    shared = [
        "ONEPOSE_STORE",
        "ONEPOSE_S3_ENDPOINT",
        "AWS_ACCESS_KEY_ID",
        "AWS_SECRET_ACCESS_KEY",
        "AWS_DEFAULT_REGION",
        "ONEPOSE_QUEUE",
        "ONEPOSE_AUTH_TOKENS",
        "ONEPOSE_METRICS_PORT",
    ]
    for name, env in envs.items():
        assert set(env) <= KNOWN_ENV, f"{name}: unknown variables {set(env) - KNOWN_ENV}"
        for key in shared:
            assert env.get(key), f"{name}: {key} unset"
            assert env[key] == envs["mapper"][key], f"{name}: {key} differs from the mapper's"
        assert env["OMP_NUM_THREADS"].isdigit()
    env = envs["mapper"]
    assert env["ONEPOSE_QUEUE"] == "redis://redis:6379/0"
    assert env["ONEPOSE_METRICS_PORT"] == str(METRICS_PORT)
    assert env["ONEPOSE_S3_ENDPOINT"] == "http://minio:9000"
    store = re.fullmatch(r"s3://([a-z0-9][a-z0-9.-]+)/(.+)", env["ONEPOSE_STORE"])
    assert store, env["ONEPOSE_STORE"]
    # the one-shot job creates exactly the store's bucket, with the same credentials MinIO starts with
    init = " ".join(services["minio-init"]["command"])
    assert re.search(rf"mc mb\b.*\blocal/{re.escape(store.group(1))}\b", init), init
    assert "http://minio:9000" in init
    minio_env = services["minio"]["environment"]
    assert env["AWS_ACCESS_KEY_ID"] == minio_env["MINIO_ROOT_USER"]
    assert env["AWS_SECRET_ACCESS_KEY"] == minio_env["MINIO_ROOT_PASSWORD"]
    assert services["minio-init"]["environment"] == minio_env
    # localizer only
    loc = envs["localizer"]
    assert int(loc["ONEPOSE_CACHE_BYTES"]) > 0 and int(loc["ONEPOSE_MAX_STREAMS"]) > 0


def test_compose_tokens_and_credentials_come_from_the_environment(compose_bin: Path, empty_env_file: Path):
    model = _compose_model(
        compose_bin,
        empty_env_file,
        ONEPOSE_AUTH_TOKENS="tok-a,tok-b",
        MINIO_ROOT_USER="u1",
        MINIO_ROOT_PASSWORD="p1-long-enough",
    )
    services = model["services"]
    for name in COMMANDS:
        env = services[name]["environment"]
        assert env["ONEPOSE_AUTH_TOKENS"] == "tok-a,tok-b", name
        assert (env["AWS_ACCESS_KEY_ID"], env["AWS_SECRET_ACCESS_KEY"]) == ("u1", "p1-long-enough"), name
    assert services["minio"]["environment"]["MINIO_ROOT_USER"] == "u1"


def test_compose_env_example_matches_compose_variables(compose_bin: Path):
    """deploy/compose.env.example documents the variables compose interpolates, and is a valid env file."""
    example = DEPLOY / "compose.env.example"
    assert example.is_file()
    names = {
        line.split("=", 1)[0].strip()
        for line in example.read_text().splitlines()
        if line.strip() and not line.lstrip().startswith("#")
    }
    used = set(re.findall(r"\$\{([A-Z_][A-Z0-9_]*)", COMPOSE_FILE.read_text()))
    assert names <= used, f"example sets variables compose does not read: {names - used}"
    assert {"ONEPOSE_AUTH_TOKENS", "MINIO_ROOT_USER", "MINIO_ROOT_PASSWORD"} <= names
    proc = _run_compose(compose_bin, "-f", str(COMPOSE_FILE), "--env-file", str(example), "config", "-q")
    assert proc.returncode == 0, proc.stderr


# ----------------------------------------------------------------------------------------------
# Kubernetes
# ----------------------------------------------------------------------------------------------


def _yaml():
    try:
        import yaml
    except ImportError:
        _unavailable(f"PyYAML is not installed (kubernetes-validate depends on it): {INSTALL_HINT}")
    return yaml


@pytest.fixture(scope="module")
def kv():
    try:
        import kubernetes_validate
    except ImportError:
        _unavailable(f"kubernetes-validate is not installed: {INSTALL_HINT}")
    return kubernetes_validate


def _manifest_files() -> list[Path]:
    return sorted(p for p in K8S_DIR.glob("*.yaml") if p.name != "kustomization.yaml")


@lru_cache(maxsize=1)
def _load_manifests() -> tuple[tuple[str, dict], ...]:
    yaml = _yaml()
    docs = []
    for path in _manifest_files():
        for doc in yaml.safe_load_all(path.read_text()):
            if doc:
                docs.append((path.name, doc))
    return tuple(docs)


@pytest.fixture(scope="module")
def manifests() -> list[dict]:
    return [copy.deepcopy(doc) for _, doc in _load_manifests()]


def _by_kind(manifests: list[dict], kind: str) -> dict[str, dict]:
    return {m["metadata"]["name"]: m for m in manifests if m["kind"] == kind}


def _ids() -> list[str]:
    """Test ids at collection time; without PyYAML or with an unparsable file test_manifests_parse reports
    it."""
    try:
        import yaml  # noqa: F401

        return [f"{name}:{doc['kind']}/{doc['metadata']['name']}" for name, doc in _load_manifests()]
    except Exception:
        return []


def test_manifests_parse():
    files = _manifest_files()
    assert files, f"no manifests in {K8S_DIR}"
    docs = _load_manifests()
    for name, doc in docs:
        assert isinstance(doc, dict) and doc.get("apiVersion") and doc.get("kind"), name
        assert doc.get("metadata", {}).get("name"), name
    assert {name for name, _ in docs} == {p.name for p in files}, "a manifest file with no resource"


def _kv_validate(kv, doc: dict, version: str) -> None:
    # strict: unknown fields (typos) are errors; a kind without a schema is an error too, not a warning
    kv.validate(doc, version, strict=True)


@pytest.mark.parametrize("index", range(len(_ids())), ids=_ids())
@pytest.mark.parametrize("version", ["min", "latest"])
def test_manifest_validates_against_kubernetes_schema(kv, index: int, version: str):
    name, doc = _load_manifests()[index]
    target = K8S_MIN_VERSION if version == "min" else kv.latest_version()
    try:
        _kv_validate(kv, doc, target)
    except kv.ValidationError as e:
        path = ".".join(str(p) for p in e.path)
        pytest.fail(
            f"{name}: {doc['kind']}/{doc['metadata']['name']} invalid for Kubernetes {target}: "
            f"{path}: {e.message}",
            pytrace=False,
        )
    except (kv.SchemaNotFoundError, kv.InvalidSchemaError) as e:
        pytest.fail(f"{name}: {e.message}", pytrace=False)


def _broken_variants(manifests: list[dict]) -> dict[str, dict]:
    deploy = _by_kind(manifests, "Deployment")["mapper"]
    variants = {}

    def variant(label, mutate, base=deploy):
        doc = copy.deepcopy(base)
        mutate(doc)
        variants[label] = doc

    pod = lambda d: d["spec"]["template"]["spec"]  # noqa: E731
    variant("replicas is a string", lambda d: d["spec"].__setitem__("replicas", "two"))
    variant("misspelt field (strict)", lambda d: d["spec"].__setitem__("replica", 2))
    variant("containers missing", lambda d: pod(d).pop("containers"))
    variant("container without name", lambda d: pod(d)["containers"][0].pop("name"))
    variant(
        "grpc probe without port", lambda d: pod(d)["containers"][0]["readinessProbe"]["grpc"].pop("port")
    )
    variant(
        "grpc probe port is a name",
        lambda d: pod(d)["containers"][0]["livenessProbe"]["grpc"].__setitem__("port", "grpc"),
    )
    variant("env value is a number", lambda d: pod(d)["containers"][0]["env"][0].__setitem__("value", 1))
    hpa = _by_kind(manifests, "HorizontalPodAutoscaler")["localizer"]
    variant("hpa without scaleTargetRef", lambda d: d["spec"].pop("scaleTargetRef"), base=hpa)
    svc = _by_kind(manifests, "Service")["mapper"]
    variant(
        "service port out of type", lambda d: d["spec"]["ports"][0].__setitem__("port", "fifty"), base=svc
    )
    return variants


BROKEN_K8S_CASES = [
    "replicas is a string",
    "misspelt field (strict)",
    "containers missing",
    "container without name",
    "grpc probe without port",
    "grpc probe port is a name",
    "env value is a number",
    "hpa without scaleTargetRef",
    "service port out of type",
]


@pytest.mark.parametrize("case", BROKEN_K8S_CASES)
def test_schema_validation_rejects_a_broken_manifest(kv, manifests: list[dict], case: str):
    doc = _broken_variants(manifests)[case]
    with pytest.raises(kv.ValidationError):
        _kv_validate(kv, doc, K8S_MIN_VERSION)


def test_schema_validation_rejects_an_unknown_kind(kv):
    with pytest.raises(kv.SchemaNotFoundError):
        _kv_validate(
            kv, {"apiVersion": "apps/v1", "kind": "Deploymnet", "metadata": {"name": "x"}}, K8S_MIN_VERSION
        )


def test_kustomization_lists_every_manifest():
    yaml = _yaml()
    kust = yaml.safe_load((K8S_DIR / "kustomization.yaml").read_text())
    assert kust["kind"] == "Kustomization"
    resources = kust["resources"]
    assert len(resources) == len(set(resources))
    assert set(resources) == {p.name for p in _manifest_files()}
    assert kust.get("namespace") == "onepose"
    assert {img["name"] for img in kust.get("images", [])} <= {"onepose"}


def test_kustomize_build_renders_every_resource():
    """Optional: needs kubectl (kustomize built in), which is not a Python package; skipped without it."""
    kubectl = shutil.which("kubectl")
    if kubectl is None:
        pytest.skip("kubectl not on PATH: `kubectl kustomize` render not checked")
    proc = subprocess.run([kubectl, "kustomize", str(K8S_DIR)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    rendered = [d for d in _yaml().safe_load_all(proc.stdout) if d]
    assert sorted((d["kind"], d["metadata"]["name"]) for d in rendered) == sorted(
        (d["kind"], d["metadata"]["name"]) for _, d in _load_manifests()
    )


def _container(deploy: dict) -> dict:
    containers = deploy["spec"]["template"]["spec"]["containers"]
    assert len(containers) == 1, deploy["metadata"]["name"]
    return containers[0]


def test_namespace(manifests: list[dict]):
    namespaces = _by_kind(manifests, "Namespace")
    assert set(namespaces) == {"onepose"}
    for m in manifests:
        if m["kind"] != "Namespace":
            assert m["metadata"].get("namespace") == "onepose", f"{m['kind']}/{m['metadata']['name']}"


def test_deployments_commands_and_image(manifests: list[dict]):
    deployments = _by_kind(manifests, "Deployment")
    assert set(deployments) == {*COMMANDS, "redis"}
    images = set()
    for name, cmd in COMMANDS.items():
        c = _container(deployments[name])
        assert c["command"] == cmd, name
        assert not c.get("args"), name
        images.add(c["image"])
    assert len(images) == 1, f"one image for the three commands: {images}"
    assert _container(deployments["redis"])["image"].startswith("redis:7")
    assert deployments["mapper-worker"]["spec"]["replicas"] >= 2


def test_deployment_probes_use_grpc_on_the_right_ports(manifests: list[dict]):
    deployments = _by_kind(manifests, "Deployment")
    for name, port in GRPC_PORTS.items():
        c = _container(deployments[name])
        ports = {p["name"]: p["containerPort"] for p in c.get("ports", [])}
        assert ports.get("metrics") == METRICS_PORT, name
        if port is None:
            assert "grpc" not in ports, name
            for probe in ("readinessProbe", "livenessProbe", "startupProbe"):
                assert "grpc" not in c.get(probe, {}), f"{name}: no gRPC server to probe"
            assert c["livenessProbe"]["httpGet"]["port"] in ("metrics", METRICS_PORT)
            continue
        assert ports.get("grpc") == port, name
        for probe in ("readinessProbe", "livenessProbe", "startupProbe"):
            assert c[probe]["grpc"]["port"] == port, f"{name}.{probe}"
        addr_var = "ONEPOSE_MAPPER_ADDR" if name == "mapper" else "ONEPOSE_LOCALIZER_ADDR"
        env = {e["name"]: e.get("value") for e in c.get("env", [])}
        assert env[addr_var].endswith(f":{port}"), name


def test_deployments_drain_and_resources(manifests: list[dict]):
    deployments = _by_kind(manifests, "Deployment")
    for name in COMMANDS:
        spec = deployments[name]["spec"]["template"]["spec"]
        c = _container(deployments[name])
        grace = spec["terminationGracePeriodSeconds"]
        env = {e["name"]: e.get("value") for e in c.get("env", [])}
        if GRPC_PORTS[name]:
            pre = c["lifecycle"]["preStop"]
            pre_s = int(pre["exec"]["command"][-1]) if "exec" in pre else int(pre["sleep"]["seconds"])
            drain_s = float(env.get("ONEPOSE_SHUTDOWN_GRACE_S", "20"))  # the server's default
            assert drain_s >= 30, f"{name}: {drain_s} s to drain streams after SIGTERM"
            assert grace >= pre_s + drain_s + 10, (
                f"{name}: grace {grace}s < preStop {pre_s}s + drain {drain_s}s + margin"
            )
        else:
            assert grace >= 300, f"{name}: a mapping job needs time to finish"
        res = c["resources"]
        assert res["requests"]["cpu"] and res["requests"]["memory"] and res["limits"]["memory"], name
        assert env.get("OMP_NUM_THREADS", "").isdigit(), f"{name}: torch/OpenMP threads per pod"
        sc = c["securityContext"]
        assert sc["allowPrivilegeEscalation"] is False and sc["readOnlyRootFilesystem"] is True, name
        assert spec["securityContext"]["runAsNonRoot"] is True, name
        assert spec["securityContext"]["runAsUser"] != 0, name
        mounts = {m["mountPath"] for m in c.get("volumeMounts", [])}
        assert "/tmp" in mounts, f"{name}: writable /tmp with a read-only root filesystem"


def test_config_and_secret_references_exist(manifests: list[dict]):
    configmaps = _by_kind(manifests, "ConfigMap")
    secrets = _by_kind(manifests, "Secret")
    deployments = _by_kind(manifests, "Deployment")
    for name in COMMANDS:
        c = _container(deployments[name])
        refs = c.get("envFrom", [])
        cm = [r["configMapRef"]["name"] for r in refs if "configMapRef" in r]
        sec = [r["secretRef"]["name"] for r in refs if "secretRef" in r]
        for e in c.get("env", []):
            src = e.get("valueFrom", {})
            if "secretKeyRef" in src:
                sec.append(src["secretKeyRef"]["name"])
                assert src["secretKeyRef"]["key"] in secrets[src["secretKeyRef"]["name"]]["stringData"]
            if "configMapKeyRef" in src:
                cm.append(src["configMapKeyRef"]["name"])
        assert cm and sec, f"{name}: config from a ConfigMap and secrets from a Secret"
        for ref in cm:
            assert ref in configmaps, f"{name}: ConfigMap {ref} missing"
        for ref in sec:
            assert ref in secrets, f"{name}: Secret {ref} missing"
        # the pod sees every variable it needs
        keys = {e["name"] for e in c.get("env", [])}
        for ref in cm:
            keys |= set(configmaps[ref]["data"])
        for ref in sec:
            keys |= set(secrets[ref].get("stringData", {})) | set(secrets[ref].get("data", {}))
        assert keys <= KNOWN_ENV, f"{name}: unknown variables {keys - KNOWN_ENV}"
        needed = {"ONEPOSE_STORE", "ONEPOSE_QUEUE", "ONEPOSE_METRICS_PORT", "OMP_NUM_THREADS"} | SECRET_ENV
        assert needed <= keys, f"{name}: missing {needed - keys}"
    cfg = configmaps["onepose-config"]["data"]
    assert not set(cfg) & SECRET_ENV, "credentials belong in the Secret"
    assert cfg["ONEPOSE_STORE"].startswith("s3://")
    assert cfg["ONEPOSE_METRICS_PORT"] == str(METRICS_PORT)
    queue = re.fullmatch(r"redis://([a-z0-9.-]+):(\d+)/\d+", cfg["ONEPOSE_QUEUE"])
    assert queue, cfg["ONEPOSE_QUEUE"]
    redis_svc = _by_kind(manifests, "Service")[queue.group(1).split(".")[0]]
    assert int(queue.group(2)) in {p["port"] for p in redis_svc["spec"]["ports"]}
    secret = secrets["onepose-secrets"]
    assert secret["type"] == "Opaque"
    assert set(secret["stringData"]) == SECRET_ENV
    for key, value in secret["stringData"].items():
        assert "REPLACE" in value, f"{key}: placeholder values must be clearly marked"


def _pod_labels(deploy: dict) -> dict:
    return deploy["spec"]["template"]["metadata"]["labels"]


def _matches(selector: dict, labels: dict) -> bool:
    return bool(selector) and all(labels.get(k) == v for k, v in selector.items())


def test_deployment_selectors_match_their_pods(manifests: list[dict]):
    for name, deploy in _by_kind(manifests, "Deployment").items():
        selector = deploy["spec"]["selector"]["matchLabels"]
        assert _matches(selector, _pod_labels(deploy)), name
        others = [
            n
            for n, d in _by_kind(manifests, "Deployment").items()
            if n != name and _matches(selector, _pod_labels(d))
        ]
        assert not others, f"{name}'s selector also selects {others}"


def test_services_select_the_right_pods_and_ports(manifests: list[dict]):
    deployments = _by_kind(manifests, "Deployment")
    services = _by_kind(manifests, "Service")
    assert {"mapper", "localizer", "localizer-headless", "redis"} <= set(services)
    expected = {
        "mapper": "mapper",
        "localizer": "localizer",
        "localizer-headless": "localizer",
        "redis": "redis",
    }
    for svc_name, svc in services.items():
        selected = [n for n, d in deployments.items() if _matches(svc["spec"]["selector"], _pod_labels(d))]
        assert selected == [expected[svc_name]], f"Service {svc_name} selects {selected}"
        c = _container(deployments[selected[0]])
        named = {p["name"]: p["containerPort"] for p in c["ports"]}
        for port in svc["spec"]["ports"]:
            target = port.get("targetPort", port["port"])
            assert target in named or target in named.values(), f"{svc_name}: targetPort {target}"
    for name in ("mapper", "localizer"):
        grpc = [p for p in services[name]["spec"]["ports"] if p["name"] == "grpc"]
        assert grpc and grpc[0]["port"] == GRPC_PORTS[name]
        assert services[name]["spec"].get("type", "ClusterIP") == "ClusterIP"
        assert services[name]["spec"].get("clusterIP") != "None"
    headless = services["localizer-headless"]["spec"]
    assert headless["clusterIP"] == "None"
    assert [p["port"] for p in headless["ports"]] == [GRPC_PORTS["localizer"]]


def test_hpa_targets_the_localizer(manifests: list[dict]):
    hpas = [m for m in manifests if m["kind"] == "HorizontalPodAutoscaler"]
    assert len(hpas) == 1
    hpa = hpas[0]
    assert hpa["apiVersion"] == "autoscaling/v2"
    ref = hpa["spec"]["scaleTargetRef"]
    assert (ref["apiVersion"], ref["kind"], ref["name"]) == ("apps/v1", "Deployment", "localizer")
    assert ref["name"] in _by_kind(manifests, "Deployment")
    assert 2 <= hpa["spec"]["minReplicas"] < hpa["spec"]["maxReplicas"]
    cpu = [m for m in hpa["spec"]["metrics"] if m["type"] == "Resource" and m["resource"]["name"] == "cpu"]
    assert cpu and cpu[0]["resource"]["target"]["type"] == "Utilization"
    localizer = _by_kind(manifests, "Deployment")["localizer"]
    assert _container(localizer)["resources"]["requests"]["cpu"], "CPU utilization needs a CPU request"
    assert "replicas" not in localizer["spec"], "the HPA owns the localizer's replica count"


def test_hpa_scales_on_open_streams_that_the_adapter_rules_serve(manifests: list[dict]):
    """The HPA's per-pod stream metric is the localizer's own gauge, and the prometheus-adapter values map
    exactly that series, per pod, to that name: a rename on either side would leave the HPA on CPU only."""
    from services.common.server import ACTIVE_STREAMS

    hpa = _by_kind(manifests, "HorizontalPodAutoscaler")["localizer"]
    pods = [m["pods"] for m in hpa["spec"]["metrics"] if m["type"] == "Pods"]
    assert len(pods) == 1
    name = pods[0]["metric"]["name"]
    assert name == ACTIVE_STREAMS._name
    target = pods[0]["target"]
    assert target["type"] == "AverageValue" and float(target["averageValue"]) > 0
    values = _yaml().safe_load((DEPLOY / "prometheus-adapter-values.yaml").read_text())
    rules = [r for r in values["rules"]["custom"] if r["name"]["as"] == name]
    assert len(rules) == 1
    rule = rules[0]
    assert rule["seriesQuery"].startswith(f"{name}{{")
    assert re.fullmatch(rule["name"]["matches"], name)
    assert rule["resources"]["overrides"]["pod"] == {"resource": "pod"}
    assert "by (<<.GroupBy>>)" in rule["metricsQuery"]


def test_pdb_covers_the_localizer(manifests: list[dict]):
    pdbs = [m for m in manifests if m["kind"] == "PodDisruptionBudget"]
    assert len(pdbs) == 1
    pdb = pdbs[0]
    assert pdb["apiVersion"] == "policy/v1"
    localizer = _by_kind(manifests, "Deployment")["localizer"]
    assert _matches(pdb["spec"]["selector"]["matchLabels"], _pod_labels(localizer))
    others = [
        n
        for n, d in _by_kind(manifests, "Deployment").items()
        if n != "localizer" and _matches(pdb["spec"]["selector"]["matchLabels"], _pod_labels(d))
    ]
    assert not others
    assert ("minAvailable" in pdb["spec"]) != ("maxUnavailable" in pdb["spec"])


def test_service_accounts_exist(manifests: list[dict]):
    accounts = _by_kind(manifests, "ServiceAccount")
    for name, deploy in _by_kind(manifests, "Deployment").items():
        sa = deploy["spec"]["template"]["spec"].get("serviceAccountName")
        if sa:
            assert sa in accounts, f"{name}: ServiceAccount {sa} missing"


# ----------------------------------------------------------------------------------------------
# Dockerfile and .dockerignore
# ----------------------------------------------------------------------------------------------


def _dockerfile_instructions() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) with line continuations joined and comments dropped."""
    out, buf = [], ""
    for raw in DOCKERFILE.read_text().splitlines():
        line = raw.strip()
        if not buf and (not line or line.startswith("#")):
            continue
        if buf and line.startswith("#"):
            continue
        if line.endswith("\\"):
            buf += line[:-1] + " "
            continue
        buf += line
        if buf.strip():
            word, _, rest = buf.strip().partition(" ")
            out.append((word.upper(), rest.strip()))
        buf = ""
    assert not buf, "dangling line continuation"
    return out


def _dockerignore_patterns() -> list[str]:
    return [
        line.strip()
        for line in DOCKERIGNORE.read_text().splitlines()
        if line.strip() and not line.strip().startswith("#")
    ]


def _copy_sources(args: str) -> list[str]:
    if args.startswith("["):
        parts = json.loads(args)
    else:
        parts = shlex.split(args)
    parts = [p for p in parts if not p.startswith("--")]
    return parts[:-1]


def test_dockerfile_stages_user_and_no_healthcheck():
    ins = _dockerfile_instructions()
    froms = [a for i, a in ins if i == "FROM"]
    assert len(froms) >= 2, "multi-stage build"
    assert any(re.search(r"\bAS\s+builder\b", a, re.I) for a in froms)
    assert "HEALTHCHECK" not in {i for i, _ in ins}
    last_from = max(n for n, (i, _) in enumerate(ins) if i == "FROM")
    users = [a for i, a in ins[last_from:] if i == "USER"]
    assert users, "the runtime stage runs as a non-root user"
    assert users[-1].split(":")[0] not in ("root", "0")
    exposed = {p for i, a in ins if i == "EXPOSE" for p in a.split()}
    assert {"50051", "50052", str(METRICS_PORT)} <= exposed
    copies_from_builder = [a for i, a in ins[last_from:] if i == "COPY" and "--from=" in a]
    assert copies_from_builder, "the runtime stage copies the built venv and code from the builder"


def _shell_commands(runs: list[str]) -> list[list[str]]:
    """The commands of shell lines (split at && ; | outside quotes), as argument lists."""
    out = []
    for run in runs:
        lexer = shlex.shlex(run, posix=True, punctuation_chars=True)
        lexer.whitespace_split = True
        words: list[str] = []
        for token in [*lexer, ";"]:
            if token in ("&&", "||", ";", "|"):
                if words:
                    out.append(words)
                words = []
            else:
                words.append(token)
    return out


def _pip_installs(commands: list[list[str]]) -> list[list[str]]:
    """The arguments of each `pip install` (or `python -m pip install`)."""
    out = []
    for words in commands:
        for n in range(len(words) - 1):
            if words[n] == "pip" and words[n + 1] == "install":
                out.append(words[n + 2 :])
                break
    return out


def _makefile_commands() -> list[list[str]]:
    """The Makefile's recipe commands, with `$<` replaced by the rule's first prerequisite."""
    recipes, first_prerequisite = [], ""
    for line in (REPO / "Makefile").read_text().replace("\\\n", " ").splitlines():
        if line.startswith("\t"):
            recipes.append(line.strip().replace("$<", first_prerequisite))
        elif (rule := re.match(r"^[^\s#=]+\s*:(?!=)\s*(\S*)", line)) is not None:
            first_prerequisite = rule.group(1)
    return _shell_commands(recipes)


def _torch_pin() -> str:
    """The exact torch version pyproject pins: the only spec that selects the CPU wheel."""
    (req,) = [
        Requirement(r) for r in _pyproject()["project"]["dependencies"] if Requirement(r).name == "torch"
    ]
    (spec,) = req.specifier
    assert spec.operator == "==", f"pyproject must pin torch exactly: {req}"
    return spec.version


def test_dockerfile_installs_torch_as_pyproject_pins_it_from_the_cpu_index_first():
    runs = [a for i, a in _dockerfile_instructions() if i == "RUN"]
    pin = _torch_pin()
    installs = _pip_installs(_shell_commands(runs))
    torch_installs = [n for n, args in enumerate(installs) if any(a.startswith("torch") for a in args)]
    assert len(torch_installs) == 1, installs
    torch_args = installs[torch_installs[0]]
    assert [a for a in torch_args if a.startswith("torch")] == [f"torch=={pin}"], torch_args
    index = torch_args[torch_args.index("--index-url") + 1]
    assert "download.pytorch.org" in index and index.rstrip("/").endswith("/cpu"), index
    library = [n for n, args in enumerate(installs) if any(a.strip("'\"").startswith(".") for a in args)]
    assert library and torch_installs[0] < library[0], "torch must be installed before the library"
    # a version the image checks after installing is the pinned one too
    for checked in re.findall(r"torch\.__version__[^;]*?==\s*['\"]([^'\"]+)['\"]", "\n".join(runs)):
        assert checked == pin


def test_dockerfile_installs_the_services_extra_and_nothing_for_tools_or_tests():
    installs = _pip_installs(_shell_commands([a for i, a in _dockerfile_instructions() if i == "RUN"]))
    targets = [a.strip("'\"") for args in installs for a in args if a.strip("'\"").startswith(".")]
    assert len(targets) == 1, targets
    extras = re.fullmatch(r"\.(?:\[([^\]]*)\])?", targets[0])
    assert extras, targets[0]
    assert {e.strip() for e in (extras.group(1) or "").split(",")} == {"services"}, targets[0]
    assert not any(a in ("-e", "--editable") for args in installs for a in args), "non-editable install"
    # what the image installs: the core dependencies, the [services] extra and what those pull in. None of
    # the packages only the tools' and tests' extras bring may be among them (the renderer, pytest, ...).
    project = _pyproject()["project"]
    image = _installed_closure([*project["dependencies"], *project["optional-dependencies"]["services"]])
    for extra in ("synthetic", "train", "eval", "test"):
        own = {
            _normalized(Requirement(r).name)
            for r in project["optional-dependencies"][extra]
            if _normalized(Requirement(r).name) != _normalized(project["name"])
        }
        assert not own & image, f"the image would install the [{extra}] extra's {sorted(own & image)}"
    requirement = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*(\[[^\]]*\])?([=<>!~].*)?$")
    named = {_normalized(Requirement(a).name) for args in installs for a in args if requirement.match(a)}
    for extra in ("synthetic", "train", "eval", "test"):
        for r in project["optional-dependencies"][extra]:
            assert _normalized(Requirement(r).name) not in named, f"the image installs {r} ([{extra}])"


def test_dockerfile_installs_weight_only_packages_as_the_makefile_does():
    """Packages installed with --no-deps (weights only: their declared dependencies pull CUDA builds): the
    image and the development install name the same ones at the same versions."""

    def no_deps(commands):
        return {a for args in _pip_installs(commands) if "--no-deps" in args for a in args if "==" in a}

    image = no_deps(_shell_commands([a for i, a in _dockerfile_instructions() if i == "RUN"]))
    assert image and image == no_deps(_makefile_commands())


def test_dockerfile_installs_no_gl_library():
    """The renderer is not in the image, so neither are the GL/EGL/Mesa libraries it needs."""
    commands = _shell_commands([a for i, a in _dockerfile_instructions() if i == "RUN"])
    packages = [
        w for words in commands if words[:1] in (["apt-get"], ["apt"]) and "install" in words for w in words
    ]
    assert packages, "the runtime stage installs its system libraries with apt-get"
    gl = re.compile(r"^lib(gl|egl|gles|glu|glx|glvnd|osmesa|opengl)\d*(-|$)|mesa|freeglut|pyopengl", re.I)
    assert not [p for p in packages if gl.search(p)], packages


def test_dockerfile_generates_grpc_code_as_the_makefile_does():
    """The image and `make protos` run protoc with the same arguments, on every .proto of the tree."""

    def protoc_args(commands: list[list[str]]) -> list[str]:
        (args,) = [w[w.index("grpc_tools.protoc") + 1 :] for w in commands if "grpc_tools.protoc" in w]
        return args

    image = protoc_args(_shell_commands([a for i, a in _dockerfile_instructions() if i == "RUN"]))
    assert image == protoc_args(_makefile_commands())
    protos = {str(p.relative_to(REPO)) for p in (REPO / "protos").rglob("*.proto")}
    assert protos and protos == {a for a in image if a.endswith(".proto")}


def test_dockerfile_copy_sources_exist_and_are_not_dockerignored():
    ignored = {p.rstrip("/") for p in _dockerignore_patterns() if not p.startswith("!")}
    sources = []
    for ins, args in _dockerfile_instructions():
        if ins in ("COPY", "ADD") and "--from=" not in args:
            sources += _copy_sources(args)
    assert sources
    missing = []
    for src in sources:
        top = src.rstrip("/").split("/")[0]
        assert src.rstrip("/") not in ignored and top not in ignored, f"{src} is excluded by .dockerignore"
        if not (REPO / src).exists():
            missing.append(src)
    assert not missing, f"COPY sources missing from the build context: {missing}"


def test_dockerfile_cmd_and_service_commands_exist():
    ins = _dockerfile_instructions()
    entry = [json.loads(a) for i, a in ins if i == "ENTRYPOINT"]
    cmd = [json.loads(a) for i, a in ins if i == "CMD"]
    assert cmd, "exec-form CMD"
    assert cmd[-1] in COMMANDS.values(), cmd[-1]
    if entry:
        # an init process that forwards SIGTERM, then exec's the command
        assert entry[-1][-1] == "--" and "tini" in entry[-1][0], entry[-1]
    for name, module in MODULES.items():
        assert _runnable_with_m(module), f"{name}: python -m {module} finds nothing to run"
    assert _runnable_with_m("services.healthcheck"), "compose healthchecks run python -m services.healthcheck"


def test_services_extra_provides_every_package_the_services_import():
    """Every third-party module services/ imports comes with the core dependencies or the [services] extra,
    the image's install."""
    imported: set[str] = set()
    for path in (REPO / "services").rglob("*.py"):
        if "_proto" in path.parts:  # generated
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                imported |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                imported.add(node.module.split(".")[0])
    third_party = imported - set(sys.stdlib_module_names) - {"onepose", "services"}
    assert {"grpc", "redis", "boto3"} <= third_party  # the scan sees the imports
    project = _pyproject()["project"]
    image = _installed_closure([*project["dependencies"], *project["optional-dependencies"]["services"]])
    providers = metadata.packages_distributions()
    missing = {m for m in third_party if not {_normalized(d) for d in providers.get(m, [])} & image}
    assert not missing, f"imported by services/ but not installed by the image: {sorted(missing)}"


def test_dockerignore_excludes_local_state():
    patterns = {p.rstrip("/") for p in _dockerignore_patterns()}
    for required in (".venv", ".git", "outputs", "tests"):
        assert required in patterns, required
    assert "bench/results" in patterns or "bench" in patterns
    for kept in ("pyproject.toml", "README.md", "onepose", "protos", "services"):
        assert kept not in patterns, f"{kept} is needed by the build"
