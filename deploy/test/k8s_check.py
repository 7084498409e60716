"""Checks the Kubernetes manifests of deploy/k8s/base against the Kubernetes schemas
(kubernetes-validate, strict: unknown fields are errors) and against each other.

    python deploy/test/k8s_check.py BUILT.yaml BASE_DIR [PODMONITOR.yaml]

BUILT.yaml is the kustomize output of BASE_DIR (`kubectl kustomize`), or "-" when no
kustomize is at hand: then the base's files are checked one by one and the cross-checks
run on them (names not yet suffixed by the generators). PODMONITOR.yaml (the Prometheus
Operator's, deploy/k8s/monitoring) is checked against the pods it must select.
Exits non-zero with a message naming the resource and the problem.
"""

import pathlib
import sys

import kubernetes_validate
import yaml

K8S_VERSION = "1.33.0"
# The most seeds one learner serves whose ports (gRPC, health, metrics: each + k) the
# manifests keep apart.
MAX_SEEDS = 64


def fail(msg):
    print(f"k8s_check: FAIL: {msg}", file=sys.stderr)
    sys.exit(1)


def load_all(paths):
    docs = []
    for p in paths:
        for d in yaml.safe_load_all(pathlib.Path(p).read_text()):
            if d is not None:
                docs.append((str(p), d))
    return docs


def validate(docs):
    for path, d in docs:
        name = f"{d.get('kind')}/{d.get('metadata', {}).get('name')} ({path})"
        try:
            kubernetes_validate.validate(d, K8S_VERSION, strict=True)
        except kubernetes_validate.ValidationError as e:
            fail(f"{name} is not a valid Kubernetes {K8S_VERSION} object: {e.message} at {list(e.path)}")
        print(f"k8s_check: {name} valid for Kubernetes {K8S_VERSION}")


def one(docs, kind, name):
    found = [d for _, d in docs if d["kind"] == kind and d["metadata"]["name"] == name]
    if len(found) != 1:
        fail(f"expected one {kind} named {name}, found {len(found)}")
    return found[0]


def env_of(container):
    return {e["name"]: e.get("value") for e in container.get("env", [])}


def cross_check(docs, built):
    objs = [d for _, d in docs]
    learner = one(docs, "StatefulSet", "iqrl-learner")
    service = one(docs, "Service", "iqrl-learner")
    actors = one(docs, "StatefulSet", "iqrl-actor")
    evaluator = one(docs, "StatefulSet", "iqrl-evaluator")
    one(docs, "Namespace", "iqrl")

    spec = learner["spec"]
    if spec["replicas"] != 1:
        fail("the learner must have exactly 1 replica")
    pod = spec["template"]["spec"]
    (c,) = pod["containers"]
    if str(c["resources"]["limits"].get("nvidia.com/gpu")) != "1":
        fail("the learner must request nvidia.com/gpu: 1")
    if "nvidia.com/gpu.product" not in pod.get("nodeSelector", {}):
        fail("the learner needs a GPU-model nodeSelector (nvidia.com/gpu.product)")
    # The gRPC port serves TLS, which the kubelet's probes cannot speak: they ask the
    # plaintext health-only port (IQRL_HEALTH_LISTEN).
    env = env_of(c)
    if not env.get("IQRL_TLS_CERT") or not env.get("IQRL_TLS_KEY"):
        fail("the learner must serve TLS (IQRL_TLS_CERT, IQRL_TLS_KEY)")
    health_port = int(env.get("IQRL_HEALTH_LISTEN", ":0").rsplit(":", 1)[1])
    ports = {p["name"]: p["containerPort"] for p in c["ports"]}
    if ports.get("health") != health_port:
        fail("the learner needs a container port `health` at IQRL_HEALTH_LISTEN's port")
    for probe in ("readinessProbe", "startupProbe", "livenessProbe"):
        g = c.get(probe, {}).get("grpc")
        if not g or g["port"] != health_port:
            fail(f"the learner's {probe} must be a grpc probe on its health port")
    # Several seeds (IQRL_SEEDS) serve seed k on each of these ports + k: the health and
    # metrics ports must stay clear of the gRPC ports of up to MAX_SEEDS seeds.
    grpc_port = int(env["IQRL_LISTEN"].rsplit(":", 1)[1])
    metrics_port = int(env["IQRL_METRICS_LISTEN"].rsplit(":", 1)[1])
    for name, p in (("health", health_port), ("metrics", metrics_port)):
        if abs(p - grpc_port) < MAX_SEEDS:
            fail(f"the learner's {name} port {p} is within {MAX_SEEDS} of its gRPC port {grpc_port}: seed k's ports (+ k) would collide")
    mounts = {m["name"]: m["mountPath"] for m in c["volumeMounts"]}
    claims = [t["metadata"]["name"] for t in spec.get("volumeClaimTemplates", [])]
    if "runs" not in claims or "IQRL_RUNS" not in env_of(c):
        fail("the learner needs a persistent volume for its run directories")
    if env_of(c)["IQRL_RUNS"].rstrip("/") != mounts["runs"].rstrip("/"):
        fail("IQRL_RUNS (the parent of the run directory) must be the runs volume")

    # The Service reaches the learner pod on its gRPC port.
    labels = spec["template"]["metadata"]["labels"]
    if any(labels.get(k) != v for k, v in service["spec"]["selector"].items()):
        fail("the learner Service's selector does not match the learner pod's labels")
    if service["spec"]["ports"][0]["targetPort"] not in ("grpc", c["ports"][0]["containerPort"]):
        fail("the learner Service does not target the gRPC port")
    url = f"https://{service['metadata']['name']}:{service['spec']['ports'][0]['port']}"
    for dep in (actors, evaluator):
        (ac,) = dep["spec"]["template"]["spec"]["containers"]
        if env_of(ac).get("IQRL_LEARNER") != url:
            fail(f"{dep['metadata']['name']} must reach the learner at {url}")
        # Pod i joins seed i mod S (actor-start): the index is the pod's ordinal.
        idx = [e for e in ac.get("env", []) if e["name"] == "IQRL_ACTOR_INDEX"]
        field = idx[0].get("valueFrom", {}).get("fieldRef", {}).get("fieldPath") if idx else None
        if field != "metadata.labels['apps.kubernetes.io/pod-index']":
            fail(f"{dep['metadata']['name']} must set IQRL_ACTOR_INDEX from the pod-index label (got {field})")
        if dep["spec"].get("podManagementPolicy") != "Parallel":
            fail(f"{dep['metadata']['name']} must start its pods in parallel (podManagementPolicy: Parallel)")
        if not env_of(ac).get("IQRL_TLS_CA"):
            fail(f"{dep['metadata']['name']} must check the learner's certificate (IQRL_TLS_CA)")
        for v in dep["spec"]["template"]["spec"]["volumes"]:
            items = [i["key"] for i in v.get("secret", {}).get("items", [])]
            if v.get("secret", {}).get("secretName", "").startswith("iqrl-tls") and items != ["ca.pem"]:
                fail(f"{dep['metadata']['name']} must mount only ca.pem of the TLS Secret")

    # Prometheus: every pod asks to be scraped on the port its container serves metrics
    # on (IQRL_METRICS_LISTEN), named `metrics`.
    for w in (learner, actors, evaluator):
        name, tmpl = w["metadata"]["name"], w["spec"]["template"]
        ann = tmpl["metadata"].get("annotations", {})
        (ct,) = tmpl["spec"]["containers"]
        listen = env_of(ct).get("IQRL_METRICS_LISTEN") or ""
        if ann.get("prometheus.io/scrape") != "true" or ann.get("prometheus.io/path") != "/metrics":
            fail(f"{name}'s pods must carry prometheus.io/scrape: \"true\" and prometheus.io/path: /metrics")
        if ":" not in listen:
            fail(f"{name} must serve metrics (IQRL_METRICS_LISTEN=0.0.0.0:PORT)")
        port = int(listen.rsplit(":", 1)[1])
        named = {p["name"]: p["containerPort"] for p in ct.get("ports", [])}
        if ann.get("prometheus.io/port") != str(port) or named.get("metrics") != port:
            fail(f"{name}: prometheus.io/port, the container port `metrics` and IQRL_METRICS_LISTEN disagree")

    # Every Secret and ConfigMap a pod uses exists (after kustomize: with its hash suffix).
    if built:
        names = {(d["kind"], d["metadata"]["name"]) for d in objs}
        for d in objs:
            if d["kind"] not in ("StatefulSet", "Deployment"):
                continue
            if d["metadata"].get("namespace") != "iqrl":
                fail(f"{d['metadata']['name']} is not in namespace iqrl")
            ps = d["spec"]["template"]["spec"]
            for v in ps.get("volumes", []):
                if "secret" in v and ("Secret", v["secret"]["secretName"]) not in names:
                    fail(f"{d['metadata']['name']} mounts a missing Secret {v['secret']['secretName']}")
            for ct in ps["containers"]:
                for ef in ct.get("envFrom", []):
                    cm = ef["configMapRef"]["name"]
                    if ("ConfigMap", cm) not in names:
                        fail(f"{d['metadata']['name']} reads a missing ConfigMap {cm}")
        cms = [d for d in objs if d["kind"] == "ConfigMap"]
        if len(cms) != 1 or not {"IQRL_TASK", "IQRL_RUN_NAME", "IQRL_SEEDS"} <= set(cms[0].get("data", {})):
            fail("the build must hold one ConfigMap (run.env) with IQRL_TASK, IQRL_RUN_NAME and IQRL_SEEDS")
        keys = sorted(sorted(d.get("data", {})) for d in objs if d["kind"] == "Secret")
        if keys != [["ca.pem", "tls.crt", "tls.key"], ["token"]]:
            fail(f"the build must hold the token Secret and the TLS Secret, found keys {keys}")
    print("k8s_check: learner, Service, actors and evaluator fit together")


def check_pod_monitor(path, docs):
    (pm,) = [d for _, d in load_all([path])]
    if pm.get("apiVersion") != "monitoring.coreos.com/v1" or pm.get("kind") != "PodMonitor":
        fail(f"{path} must be a monitoring.coreos.com/v1 PodMonitor")
    if pm["metadata"].get("namespace") != "iqrl":
        fail(f"{path} must be in namespace iqrl")
    (expr,) = pm["spec"]["selector"]["matchExpressions"]
    for kind, name in (("StatefulSet", "iqrl-learner"), ("StatefulSet", "iqrl-actor"), ("StatefulSet", "iqrl-evaluator")):
        labels = one(docs, kind, name)["spec"]["template"]["metadata"]["labels"]
        if expr["operator"] != "In" or labels.get(expr["key"]) not in expr["values"]:
            fail(f"{path} does not select the pods of {name}")
    if [e.get("port") for e in pm["spec"]["podMetricsEndpoints"]] != ["metrics"]:
        fail(f"{path} must scrape the port named metrics")
    print(f"k8s_check: {path} selects the learner, actor and evaluator pods on their metrics port")


def main():
    built, base = sys.argv[1], pathlib.Path(sys.argv[2])
    files = sorted(p for p in base.glob("*.yaml") if p.name != "kustomization.yaml")
    kust = yaml.safe_load((base / "kustomization.yaml").read_text())
    listed = set(kust["resources"])
    if listed != {p.name for p in files}:
        fail(f"kustomization.yaml resources {sorted(listed)} differ from the files {[p.name for p in files]}")
    validate(load_all(files))
    if built == "-":
        docs = load_all(files)
        cross_check(docs, built=False)
    else:
        docs = load_all([built])
        validate(docs)
        cross_check(docs, built=True)
    if len(sys.argv) > 3:
        check_pod_monitor(sys.argv[3], docs)


if __name__ == "__main__":
    main()
