# The learner: one replica on one A100. Its volume holds the run directories (config,
# eval.csv, train.csv, checkpoints/, tb/, logs/); after a pod restart learner-start finds
# the run and resumes it from its last checkpoint.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: iqrl-learner
spec:
  replicas: 1
  serviceName: iqrl-learner
  selector:
    matchLabels:
      app.kubernetes.io/name: iqrl-learner
  template:
    metadata:
      labels:
        app.kubernetes.io/name: iqrl-learner
      # Prometheus' Kubernetes pod discovery scrapes what these name (the usual relabel
      # rules); with the Prometheus Operator, deploy/k8s/monitoring/podmonitor.yaml.
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9464"
        prometheus.io/path: /metrics
    spec:
      # Change the GPU model here (GPU feature discovery's label), e.g.
      # NVIDIA-A100-SXM4-40GB, NVIDIA-H100-80GB-HBM3.
      nodeSelector:
        nvidia.com/gpu.product: NVIDIA-A100-SXM4-80GB
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      # SIGTERM first: the learner checkpoints and exits within this time.
      terminationGracePeriodSeconds: 120
      securityContext:
        runAsNonRoot: true
        runAsUser: 1000
        runAsGroup: 1000
        fsGroup: 1000
      containers:
        - name: learner
          image: iqrl-learner
          command: ["/opt/iqrl/deploy/bin/learner-start"]
          envFrom:
            - configMapRef:
                name: iqrl-run
          env:
            # The run directory is IQRL_RUNS/IQRL_RUN_NAME (run.env names it).
            - name: IQRL_RUNS
              value: /runs
            - name: IQRL_LISTEN
              value: 0.0.0.0:50051
            - name: IQRL_TOKEN_FILE
              value: /etc/iqrl/token/token
            # TLS on the gRPC port (the Secret iqrl-tls, from deploy/bin/make-tls).
            - name: IQRL_TLS_CERT
              value: /etc/iqrl/tls/tls.crt
            - name: IQRL_TLS_KEY
              value: /etc/iqrl/tls/tls.key
            # The kubelet's gRPC probes speak neither TLS nor send the token: the health
            # service alone, in plain text, on its own port. Far from 50051: with several
            # seeds (IQRL_SEEDS) seed k serves gRPC on 50051 + k, health on 50151 + k and
            # metrics on 9464 + k; the probes ask seed 1's (all seeds serve in one process).
            - name: IQRL_HEALTH_LISTEN
              value: 0.0.0.0:50151
            # Prometheus metrics, plain HTTP (no token: they hold counts, no secrets).
            - name: IQRL_METRICS_LISTEN
              value: 0.0.0.0:9464
          ports:
            - name: grpc
              containerPort: 50051
            - name: health
              containerPort: 50151
            - name: metrics
              containerPort: 9464
          # Ready = grpc.health.v1 answers SERVING for the learner's service (asked in
          # plaintext and without the token: the kubelet can send neither).
          readinessProbe:
            grpc:
              port: 50151
              service: iqrl.v1.Learner
            periodSeconds: 5
            failureThreshold: 3
          startupProbe:
            grpc:
              port: 50151
            periodSeconds: 5
            failureThreshold: 120
          livenessProbe:
            grpc:
              port: 50151
            periodSeconds: 20
            failureThreshold: 6
          resources:
            requests:
              cpu: "8"
              memory: 48Gi
            limits:
              memory: 64Gi
              nvidia.com/gpu: 1
          volumeMounts:
            - name: runs
              mountPath: /runs
            - name: token
              mountPath: /etc/iqrl/token
              readOnly: true
            - name: tls
              mountPath: /etc/iqrl/tls
              readOnly: true
      volumes:
        - name: token
          secret:
            secretName: iqrl-token
            defaultMode: 0440
        - name: tls
          secret:
            secretName: iqrl-tls
            defaultMode: 0440
  volumeClaimTemplates:
    - metadata:
        name: runs
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 100Gi
