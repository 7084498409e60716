# iQRL on Kubernetes: one learner (GPU) and a fleet of CPU actors.
#   head -c 32 /dev/urandom | od -An -tx1 | tr -d ' \n' > deploy/k8s/base/token
#   deploy/bin/make-tls deploy/k8s/base      # ca.pem, tls.crt, tls.key for iqrl-learner
#   kubectl apply -k deploy/k8s/base
# Operations (scale, resume, progress): deploy/README.md.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: iqrl
labels:
  - pairs:
      app.kubernetes.io/part-of: iqrl
resources:
  - namespace.yaml
  - learner-service.yaml
  - learner-statefulset.yaml
  - evaluator-statefulset.yaml
  - actor-statefulset.yaml
# The run: task, run directory name on the learner's volume, config overrides.
configMapGenerator:
  - name: iqrl-run
    envs:
      - run.env
# The shared token of learner and actors, from the file `token` (not in git: make a
# fresh one per cluster as shown above).
secretGenerator:
  - name: iqrl-token
    files:
      - token
  # TLS of the gRPC link, from the files deploy/bin/make-tls writes (not in git either).
  - name: iqrl-tls
    files:
      - ca.pem
      - tls.crt
      - tls.key
# Where the images come from (deploy/docker builds them).
images:
  - name: iqrl-learner
    newName: iqrl-learner
    newTag: latest
  - name: iqrl-actor
    newName: iqrl-actor
    newTag: latest
