"""cluster/kubernetes/coteach.yaml, parsed: the headless Service, the coordinator Job and the Indexed Job
of peers agree on the port, the address, the number of peers, the Secrets and the volumes; the
Secrets as docs/cluster.md creates them, mounted as Kubernetes mounts them, make the entrypoint run a
coordinator that binds the Service's port and peers that connect to it with their index as rank."""
from __future__ import annotations

import os
import re
import shlex
import shutil
from pathlib import Path

import pytest
import yaml

from coteach.runtime.security import generate_keys, load_allowlist, load_client_keys, load_server_keys
from tests.cluster.docs import commands, entrypoint_variables, section, variables
from tests.cluster.entry import COTEACH, ROOT, dry_staged, option

MANIFEST = ROOT / "cluster" / "kubernetes" / "coteach.yaml"


def objects() -> dict[tuple[str, str], dict]:
    docs = [d for d in yaml.safe_load_all(MANIFEST.read_text(encoding="utf-8")) if d]
    out = {(d["kind"], d["metadata"]["name"]): d for d in docs}
    assert len(out) == len(docs), "two objects of one kind share a name"
    return out


def job(name: str) -> dict:
    return objects()[("Job", name)]


def container(job_name: str) -> dict:
    (c,) = job(job_name)["spec"]["template"]["spec"]["containers"]
    return c


def env(job_name: str) -> dict[str, str]:
    items = container(job_name)["env"]
    assert all(set(e) == {"name", "value"} and isinstance(e["value"], str) for e in items), items
    return {e["name"]: e["value"] for e in items}


def mounts(job_name: str) -> dict[str, dict]:
    """Mount path -> the pod volume mounted there."""
    volumes = {v["name"]: v for v in job(job_name)["spec"]["template"]["spec"]["volumes"]}
    return {m["mountPath"]: volumes[m["name"]] for m in container(job_name)["volumeMounts"]}


SERVICE = "coteach-coordinator"
COORD, PEERS = "coteach-coordinator", "coteach-peers"


def test_the_manifest_holds_a_service_a_claim_and_two_jobs():
    assert set(objects()) == {("Service", SERVICE), ("PersistentVolumeClaim", "coteach-run"), ("Job", COORD),
                              ("Job", PEERS)}
    for name in (COORD, PEERS):
        assert job(name)["apiVersion"] == "batch/v1"
        assert job(name)["spec"]["template"]["spec"]["restartPolicy"] == "OnFailure"
    assert container(COORD)["args"] == ["coordinator"] and container(PEERS)["args"] == ["worker"]
    assert container(COORD)["image"] == container(PEERS)["image"]


def test_the_headless_service_selects_only_the_coordinator_pod():
    spec = objects()[("Service", SERVICE)]["spec"]
    assert spec["clusterIP"] == "None" and spec["publishNotReadyAddresses"] is True
    coord_labels = job(COORD)["spec"]["template"]["metadata"]["labels"]
    peer_labels = job(PEERS)["spec"]["template"]["metadata"]["labels"]
    assert spec["selector"].items() <= coord_labels.items()
    assert not spec["selector"].items() <= peer_labels.items()


def test_one_port_everywhere():
    (svc_port,) = objects()[("Service", SERVICE)]["spec"]["ports"]
    (container_port,) = container(COORD)["ports"]
    port = int(env(COORD)["COTEACH_PORT"])
    assert svc_port["port"] == svc_port["targetPort"] == container_port["containerPort"] == port == 5555
    assert int(env(PEERS)["COTEACH_PORT"]) == port
    assert svc_port["name"] == container_port["name"] == container(COORD)["readinessProbe"]["tcpSocket"]["port"]
    assert env(PEERS)["COTEACH_COORDINATOR"] == SERVICE  # the Service's name is the coordinator's host name


def test_the_peers_are_an_indexed_job_of_coteach_peers_pods():
    spec = job(PEERS)["spec"]
    peers = int(env(COORD)["COTEACH_PEERS"])
    assert spec["completionMode"] == "Indexed"
    assert spec["completions"] == spec["parallelism"] == int(env(PEERS)["COTEACH_PEERS"]) == peers
    assert "COTEACH_RANK" not in env(PEERS)  # the rank is JOB_COMPLETION_INDEX


def test_every_pod_s_grace_period_covers_a_step_and_a_checkpoint():
    """SIGTERM (an eviction, a deleted Job) is Ctrl-C: the step finishes and is checkpointed before the
    kubelet's SIGKILL; an evicted peer asks the coordinator for that checkpoint (LEAVE), so both Jobs get
    as long as the coordinator's own (the toy's steps take milliseconds, the flow model's up to 12 s on a
    CPU core with self-supervision, a checkpoint a second)."""
    for name in (COORD, PEERS):
        assert job(name)["spec"]["template"]["spec"]["terminationGracePeriodSeconds"] >= 120


def test_volumes_the_run_folder_on_the_claim_and_the_keys_from_secrets():
    run = mounts(COORD)[env(COORD)["COTEACH_RUN_DIR"]]
    assert run["persistentVolumeClaim"]["claimName"] == "coteach-run"
    assert "emptyDir" in mounts(PEERS)[env(PEERS)["COTEACH_RUN_DIR"]]
    for name, secret in ((COORD, "coteach-coordinator-keys"), (PEERS, "coteach-peer-keys")):
        keys = mounts(name)[env(name)["COTEACH_KEYS"]]["secret"]
        assert keys["secretName"] == secret
        assert keys["defaultMode"] & 0o007 == 0, "key files readable by other users"


def test_the_pods_run_as_the_image_s_user_and_can_read_their_secrets():
    uid = re.search(r"useradd .*--uid (\d+)", (ROOT / "docker" / "Dockerfile").read_text()).group(1)
    for name in (COORD, PEERS):
        ctx = job(name)["spec"]["template"]["spec"]["securityContext"]
        assert ctx["runAsUser"] == ctx["fsGroup"] == int(uid) and ctx["runAsNonRoot"] is True
        # a non-root user reads a Secret's files through fsGroup: the mode must let the group read
        assert mounts(name)[env(name)["COTEACH_KEYS"]]["secret"]["defaultMode"] & 0o040


def test_every_variable_is_one_the_entrypoint_reads():
    known = entrypoint_variables()
    for name in (COORD, PEERS):
        assert set(env(name)) <= known, (name, set(env(name)) - known)


def _kubectl_secrets(text: str) -> dict[str, list[str]]:
    """Secret name -> the --from-file paths of the `kubectl create secret generic` lines in ``text``."""
    out = {}
    for line in commands(text, "kubectl create secret generic"):
        words = shlex.split(line)
        out[words[4]] = [w.split("=", 1)[1] for w in words[5:] if w.startswith("--from-file=")]
    return out


def _mount_secret(paths: list[str], keys_root: Path, folder: Path, mode: int) -> Path:
    """A Secret made with --from-file (a file: one key; a folder: a key per file), mounted flat."""
    folder.mkdir()
    for path in paths:
        src = keys_root / path
        for f in sorted(src.iterdir()) if src.is_dir() else [src]:
            assert not (folder / f.name).exists(), f"two keys named {f.name}"
            shutil.copy(f, folder / f.name)
            os.chmod(folder / f.name, mode)
    return folder


@pytest.mark.parametrize("where", ["docs", "manifest"])
def test_the_secrets_as_documented_give_each_pod_what_it_needs(tmp_path, where, monkeypatch):
    text = section("Kubernetes") if where == "docs" else "\n".join(
        ln[1:].lstrip() if ln.startswith("#") else ln for ln in MANIFEST.read_text().splitlines()
        if ln.startswith("#"))
    if where == "manifest":  # the header's commands, as a code block
        text = "```bash\n" + text + "\n```"
    secrets = _kubectl_secrets(text)
    assert set(secrets) == {"coteach-coordinator-keys", "coteach-peer-keys"}
    peers = int(env(COORD)["COTEACH_PEERS"])
    root = tmp_path / "work"
    root.mkdir()
    generate_keys(root / "keys", peers)
    mode = mounts(COORD)[env(COORD)["COTEACH_KEYS"]]["secret"]["defaultMode"]
    coord_keys = _mount_secret(secrets["coteach-coordinator-keys"], root, tmp_path / "coord-secret", mode)
    peer_keys = _mount_secret(secrets["coteach-peer-keys"], root, tmp_path / "peer-secret", mode)
    assert not (peer_keys / "coordinator.key_secret").exists()  # the peers never hold the coordinator's secret

    def check_coordinator(staged: Path) -> None:  # the staged copy, while the entrypoint holds it
        assert load_allowlist(staged).for_peers(peers).keys == load_allowlist(root / "keys").for_peers(peers).keys
        assert load_server_keys(staged).public == load_server_keys(root / "keys").public

    cmd, _ = dry_staged(monkeypatch, tmp_path, check_coordinator, *container(COORD)["args"],
                        **dict(env(COORD), COTEACH_KEYS=str(coord_keys), COTEACH_RUN_DIR=str(tmp_path / "run")))
    port = env(COORD)["COTEACH_PORT"]
    assert cmd[:4] == [*COTEACH, "coordinator"] and option(cmd, "--bind") == f"tcp://0.0.0.0:{port}"
    assert option(cmd, "--peers") == str(peers)
    for index in range(peers):  # what Kubernetes sets in the pod of each completion index
        def check_worker(staged: Path, index=index) -> None:
            mine = load_client_keys(staged, index)
            assert mine.public == load_client_keys(root / "keys", index).public

        cmd, _ = dry_staged(monkeypatch, tmp_path, check_worker, *container(PEERS)["args"],
                            **dict(env(PEERS), COTEACH_KEYS=str(peer_keys), JOB_COMPLETION_INDEX=str(index)))
        assert cmd[:4] == [*COTEACH, "worker"]
        assert option(cmd, "--connect") == f"tcp://{SERVICE}:{port}" and option(cmd, "--rank") == str(index)


def test_the_kubernetes_section_names_what_the_manifest_has():
    text = section("Kubernetes")
    assert variables(text) <= entrypoint_variables()
    for name in [*env(COORD), *env(PEERS)]:  # the Docker section's table has every variable
        assert name in text or name in section("Docker"), name
    for needle in (SERVICE, PEERS, "coteach-run", "coteach-coordinator-keys", "coteach-peer-keys",
                   "JOB_COMPLETION_INDEX", "completionMode: Indexed", "clusterIP: None", "publishNotReadyAddresses",
                   "Port 5555", "kubectl apply -f cluster/kubernetes/coteach.yaml"):
        assert needle in text, needle
