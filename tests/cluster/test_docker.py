"""docker/: the Dockerfiles (pins, layer order, what the build context holds) and compose.yaml (parsed:
services, ports, secrets, volumes, healthcheck, and what its environment makes the entrypoint run),
checked against docs/cluster.md's Docker and docker compose sections."""
from __future__ import annotations

import fnmatch
import re
from pathlib import Path

import pytest
import yaml

from coteach.runtime.security import generate_keys
from tests.cluster.docs import entrypoint_variables, section, variables
from tests.cluster.entry import COTEACH, ROOT, dry, option

DOCKER = ROOT / "docker"
COMPOSE = DOCKER / "compose.yaml"
INTERPOLATION = re.compile(r"\$\{([A-Z_]+)(?::-([^}]*))?\}")


def interpolate(value, env: dict[str, str]):
    """Compose's ${VAR:-default} in every string of ``value``."""
    if isinstance(value, dict):
        return {k: interpolate(v, env) for k, v in value.items()}
    if isinstance(value, list):
        return [interpolate(v, env) for v in value]
    if isinstance(value, str):
        return INTERPOLATION.sub(lambda m: env.get(m.group(1)) or (m.group(2) or ""), value)
    return value


def compose(env: dict[str, str] | None = None) -> dict:
    return interpolate(yaml.safe_load(COMPOSE.read_text(encoding="utf-8")), env or {})


def compose_variables() -> set[str]:
    """The variables compose.yaml interpolates (set in the shell that runs docker compose)."""
    return {m.group(1) for m in INTERPOLATION.finditer(COMPOSE.read_text(encoding="utf-8"))}


# -- Dockerfiles -------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["Dockerfile", "Dockerfile.cuda"])
def test_dockerfile_layers_dependencies_before_source(name):
    text = (DOCKER / name).read_text(encoding="utf-8")
    lines = [ln.strip() for ln in text.replace("\\\n", " ").splitlines() if ln.strip() and not ln.startswith("#")]
    assert re.search(r"^ARG PYTHON_IMAGE=python:3\.\d+-slim", text, re.M)
    assert "ARG TORCH_VERSION=2.13.0" in text and '"torch==${TORCH_VERSION}"' in text
    assert "PIP_NO_CACHE_DIR=1" in text and "PYTHONDONTWRITEBYTECODE=1" in text

    def first(pattern: str) -> int:
        return next(i for i, ln in enumerate(lines) if re.search(pattern, ln))

    torch, pyproject, deps = first(r"pip install .*torch=="), first(r"^COPY pyproject\.toml"), first(r"-r /tmp/requirements")
    source = min(first(r"^COPY coteach "), first(r"^COPY launcher "))
    assert torch < pyproject < deps < source < first(r"pip install --no-deps /src")
    assert first(r"^COPY docker/entrypoint\.py /usr/local/bin/coteach-entrypoint") > source
    assert lines[-1] == 'ENTRYPOINT ["coteach-entrypoint"]'
    assert re.search(r"useradd .*--uid 1000 .*coteach", text)  # the uid docs/cluster.md and the manifests use
    assert "pip install -e" not in text  # a plain install: the configs must be package data


def test_the_cpu_image_takes_torch_from_the_cpu_index():
    text = (DOCKER / "Dockerfile").read_text(encoding="utf-8")
    assert "ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu" in text
    assert '--index-url "${TORCH_INDEX}"' in text


def test_the_build_context_holds_only_what_the_image_needs():
    rules = [ln.strip() for ln in (ROOT / ".dockerignore").read_text().splitlines() if ln.strip() and ln[0] != "#"]

    def sent(path: str) -> bool:
        keep = True
        for rule in rules:
            negate, pattern = rule.startswith("!"), rule.lstrip("!").rstrip("/")
            if fnmatch.fnmatch(path, pattern) or fnmatch.fnmatch(path, pattern + "/*") \
                    or (pattern.startswith("**/") and fnmatch.fnmatch(Path(path).name, pattern[3:])):
                keep = negate
        return keep

    copied = re.findall(r"^COPY (\S+) ", (DOCKER / "Dockerfile").read_text(), re.M)
    assert set(copied) == {"pyproject.toml", "README.md", "coteach", "launcher", "docker/entrypoint.py"}
    for path in [*copied, "coteach/configs/demo.yaml", "coteach/tasks/flow/weights/general/recipe.json"]:
        assert sent(path), path
    for path in ["runs/x/metrics.jsonl", ".venv/bin/python", ".git/HEAD", "docker/keys/peer0.key_secret", "keys/x",
                 "coteach/__pycache__/x.pyc", "tests/cluster/test_docker.py"]:
        assert not sent(path), path


# -- compose.yaml ------------------------------------------------------------------------------------

def test_compose_services_share_one_image_built_from_the_cpu_dockerfile():
    services = compose()["services"]
    assert set(services) == {"coordinator", "peer"}
    coord, peer = services["coordinator"], services["peer"]
    assert coord["image"] == peer["image"] == "coteach:latest"
    assert (COMPOSE.parent / coord["build"]["context"]).resolve() == ROOT
    assert (ROOT / coord["build"]["dockerfile"]).is_file()
    assert "build" not in peer  # built once
    assert coord["init"] is True and peer["init"] is True


@pytest.mark.parametrize("peers", [None, "4"])
def test_compose_peers_port_and_address_agree(tmp_path, peers):
    env = {"COTEACH_PEERS": peers} if peers else {}
    services = compose(env)["services"]
    coord, peer = services["coordinator"]["environment"], services["peer"]["environment"]
    want = peers or "2"
    assert coord["COTEACH_PEERS"] == peer["COTEACH_PEERS"] == want
    assert str(services["peer"]["deploy"]["replicas"]) == want
    port = coord["COTEACH_PORT"]
    assert port == peer["COTEACH_PORT"] == "5555" and services["coordinator"]["expose"] == [port]
    assert peer["COTEACH_COORDINATOR"] in services  # the coordinator's service name is its host name
    # what the entrypoint makes of each service's environment (keys: a generated folder in place of the secret)
    keys = generate_keys(tmp_path / "keys", int(want))
    run_env = dict(coord, COTEACH_KEYS=str(keys), COTEACH_RUN_DIR=str(tmp_path / "run"))
    cmd = dry(tmp_path, **{k: str(v) for k, v in run_env.items()})
    assert cmd[:4] == [*COTEACH, "coordinator"] and option(cmd, "--bind") == f"tcp://0.0.0.0:{port}"
    assert option(cmd, "--peers") == want and option(cmd, "--config") == "demo.yaml"
    run_env = dict(peer, COTEACH_KEYS=str(keys), COTEACH_RANK_DIR=str(tmp_path / "ranks"))
    cmd = dry(tmp_path, **{k: str(v) for k, v in run_env.items()})
    assert cmd[:4] == [*COTEACH, "worker"] and option(cmd, "--connect") == f"tcp://coordinator:{port}"
    assert option(cmd, "--rank") == "0" and option(cmd, "--task") == "flow"


def test_compose_keys_are_one_secret_mounted_where_the_entrypoint_reads_them():
    data = compose()
    (name,) = data["secrets"]
    assert data["secrets"][name]["file"] == "./keys"
    for service in data["services"].values():
        assert service["secrets"] == [name]
        assert service["environment"]["COTEACH_KEYS"] == f"/run/secrets/{name}"  # compose's mount point


def test_compose_volumes_hold_the_run_the_checkpoints_and_the_rank_locks():
    data = compose()
    declared = set(data["volumes"])
    for name, service in data["services"].items():
        mounts = dict(v.split(":", 1) for v in service["volumes"])
        assert set(mounts) <= declared, name
        env = service["environment"]
        assert env["COTEACH_RUN_DIR"] in mounts.values(), name
        if name == "peer":
            assert env["COTEACH_RANK"] == "auto" and env["COTEACH_RANK_DIR"] in mounts.values()
    peer_mounts = data["services"]["peer"]["volumes"]
    assert "peers:/work/peers" in peer_mounts and "ranks:/work/ranks" in peer_mounts


def test_compose_healthcheck_and_restarts():
    services = compose()["services"]
    coord, peer = services["coordinator"], services["peer"]
    assert coord["healthcheck"]["test"] == ["CMD", "coteach-entrypoint", "healthcheck"]
    assert peer["depends_on"] == {"coordinator": {"condition": "service_healthy"}}
    assert coord["restart"] == peer["restart"] == "on-failure"
    assert "healthcheck" not in peer


def test_compose_environment_is_what_the_entrypoint_reads():
    known = entrypoint_variables()
    for name, service in compose()["services"].items():
        assert set(service["environment"]) <= known, (name, set(service["environment"]) - known)
        assert service["environment"]["COTEACH_ROLE"] == {"coordinator": "coordinator", "peer": "worker"}[name]


# -- docs/cluster.md ---------------------------------------------------------------------------------

def test_the_docker_section_documents_every_variable_of_the_entrypoint():
    text = section("Docker")
    table = {name for row in re.findall(r"^\| (.*?) \|", text, re.M) for name in variables(row)}
    assert table == entrypoint_variables() - {"JOB_COMPLETION_INDEX"}
    assert variables(text) <= entrypoint_variables()
    assert "docker build -f docker/Dockerfile -t coteach ." in text and "docker/Dockerfile.cuda" in text


def test_the_compose_section_names_what_compose_yaml_has():
    text = section("docker compose")
    data = compose()
    assert variables(text) <= entrypoint_variables() | compose_variables()
    for name in [*data["services"], *data["secrets"], *data["volumes"]]:
        assert f"`{name}`" in text, name
    assert data["services"]["coordinator"]["environment"]["COTEACH_PORT"] in text
    assert "tcp://coordinator:5555" in text and "--scale peer=" in text and "/run/secrets/coteach_keys" in text
    assert "coteach keys generate docker/keys" in text  # the secret's default file (docker/keys)
