# For clusters with the Prometheus Operator (its CRDs; not part of deploy/k8s/base, so
# plain clusters apply the base without them): scrape the learner, the actors and the
# evaluator on their `metrics` ports every 15 s.
#   kubectl apply -f deploy/k8s/monitoring/podmonitor.yaml
# Clusters whose Prometheus discovers pods by annotation need nothing: the base's pod
# templates carry prometheus.io/scrape, port and path.
apiVersion: monitoring.coreos.com/v1
kind: PodMonitor
metadata:
  name: iqrl
  namespace: iqrl
  labels:
    app.kubernetes.io/part-of: iqrl
spec:
  selector:
    matchExpressions:
      - key: app.kubernetes.io/name
        operator: In
        values: [iqrl-learner, iqrl-actor, iqrl-evaluator]
  podMetricsEndpoints:
    - port: metrics
      path: /metrics
      interval: 15s
