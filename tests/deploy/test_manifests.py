"""The Kubernetes manifests in deploy/: each one valid against the Kubernetes API schema (kubernetes-validate's
bundled schemas, offline, strict: unknown fields are errors), and the references between them consistent."""

from __future__ import annotations

from pathlib import Path

import kubernetes_validate
import pytest
import yaml

from service.config import REPO_ROOT, Settings

DEPLOY = REPO_ROOT / "deploy"
KUBERNETES_VERSION = "1.30.0"  # the oldest release still in common support that the manifests target
# Environment variables the deployment may set that are not posebank's: boto3 reads them (an S3 bank store).
BOTO3_CREDENTIALS = {"AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY"}


def _documents() -> list[tuple[Path, dict]]:
    documents = []
    for path in sorted(DEPLOY.glob("*.yaml")):
        documents += [(path, doc) for doc in yaml.safe_load_all(path.read_text()) if doc]
    return documents


def _by_kind() -> dict[str, dict]:
    kinds: dict[str, dict] = {}
    for _, doc in _documents():
        assert doc["kind"] not in kinds, f"two {doc['kind']}s"
        kinds[doc["kind"]] = doc
    return kinds


@pytest.mark.parametrize("path, document", _documents(), ids=lambda v: v.name if isinstance(v, Path) else "")
def test_each_manifest_is_valid_for_kubernetes(path: Path, document: dict):
    kubernetes_validate.validate(document, KUBERNETES_VERSION, strict=True)


def test_the_manifests_are_the_expected_set():
    assert set(_by_kind()) == {"ConfigMap", "Secret", "PersistentVolumeClaim", "Deployment", "Service",
                               "HorizontalPodAutoscaler", "PodDisruptionBudget"}


def test_the_deployment_probes_mounts_and_references_agree():
    kinds = _by_kind()
    deployment = kinds["Deployment"]
    pod = deployment["spec"]["template"]
    labels = pod["metadata"]["labels"]
    assert deployment["spec"]["selector"]["matchLabels"].items() <= labels.items()
    (container,) = pod["spec"]["containers"]
    port = {p["name"]: p["containerPort"] for p in container["ports"]}["http"]
    config = kinds["ConfigMap"]["data"]
    assert int(config["POSEBANK_PORT"]) == port and config["POSEBANK_HOST"] == "0.0.0.0"
    assert container["readinessProbe"]["httpGet"] == {"path": "/readyz", "port": "http"}
    assert container["livenessProbe"]["httpGet"] == {"path": "/healthz", "port": "http"}

    # the shared bank store is the data dir, on the claim that pvc.yaml makes, shared by every replica
    mounts = {m["name"]: m["mountPath"] for m in container["volumeMounts"]}
    claims = {v["name"]: v["persistentVolumeClaim"]["claimName"] for v in pod["spec"]["volumes"]
              if "persistentVolumeClaim" in v}
    pvc = kinds["PersistentVolumeClaim"]
    assert claims == {"banks": pvc["metadata"]["name"]} and mounts["banks"] == config["POSEBANK_DATA_DIR"]
    assert pvc["spec"]["accessModes"] == ["ReadWriteMany"]

    # every env reference names the ConfigMap or a key of the Secret
    assert [e["configMapRef"]["name"] for e in container["envFrom"]] == [kinds["ConfigMap"]["metadata"]["name"]]
    secret = kinds["Secret"]
    env = {e["name"]: e["valueFrom"]["secretKeyRef"] for e in container["env"]}
    assert {"POSEBANK_DATABASE_URL", "POSEBANK_ADMIN_TOKEN"} <= env.keys()
    for ref in env.values():
        assert ref["name"] == secret["metadata"]["name"] and ref["key"] in secret["stringData"]
    assert secret["stringData"]["database-url"].startswith("postgresql://")

    # every POSEBANK_ variable set is a setting posebank reads; the others are boto3's credentials
    names = set(config) | set(env)
    known = {f"POSEBANK_{field.upper()}" for field in Settings.model_fields} | BOTO3_CREDENTIALS
    assert names <= known, names - known

    # the optional S3 settings are listed empty, which means unset: the manifests as given use the volume
    settings = Settings(**{name.removeprefix("POSEBANK_").lower(): value for name, value in config.items()},
                        database_url=secret["stringData"]["database-url"])
    assert settings.bank_store_url is None and settings.s3_endpoint_url is None
    assert {"POSEBANK_BANK_STORE_URL", "POSEBANK_S3_ENDPOINT_URL"} <= config.keys()

    service, hpa, pdb = kinds["Service"], kinds["HorizontalPodAutoscaler"], kinds["PodDisruptionBudget"]
    assert service["spec"]["selector"].items() <= labels.items()
    assert [p["targetPort"] for p in service["spec"]["ports"]] == ["http"]
    assert pdb["spec"]["selector"]["matchLabels"].items() <= labels.items()
    target = hpa["spec"]["scaleTargetRef"]
    assert (target["kind"], target["name"]) == ("Deployment", deployment["metadata"]["name"])
    assert hpa["spec"]["minReplicas"] >= 2 and deployment["spec"]["replicas"] >= 2


def test_an_invalid_manifest_is_refused():
    """The check can fail: a misspelt field is an error in strict mode."""
    deployment = _by_kind()["Deployment"]
    broken = {**deployment, "spec": {**deployment["spec"], "replica": 2}}
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(broken, KUBERNETES_VERSION, strict=True)
