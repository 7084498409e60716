# The actor fleet: each pod steps IQRL_ENVS environments on CPU and streams to the
# learner. Scale during a run with
#   kubectl -n iqrl scale statefulset/iqrl-actor --replicas=32
# A StatefulSet (not a Deployment) so that every pod has an ordinal: with several seeds
# in one learner (IQRL_SEEDS), pod i serves seed i mod S (deploy/bin/actor-start).
# Parallel: pods start and stop together, as a Deployment's would.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: iqrl-actor
spec:
  replicas: 8
  podManagementPolicy: Parallel
  selector:
    matchLabels:
      app.kubernetes.io/name: iqrl-actor
  template:
    metadata:
      labels:
        app.kubernetes.io/name: iqrl-actor
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9465"
        prometheus.io/path: /metrics
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 1000
        runAsGroup: 1000
      containers:
        - name: actor
          image: iqrl-actor
          command: ["/opt/iqrl/deploy/bin/actor-start"]
          envFrom:
            - configMapRef:
                name: iqrl-run
          env:
            - name: IQRL_ROLE
              value: train
            - name: IQRL_LEARNER
              value: https://iqrl-learner:50051
            - name: IQRL_TOKEN_FILE
              value: /etc/iqrl/token/token
            # The pod's ordinal (0, 1, ...): with several seeds (IQRL_SEEDS in run.env)
            # pod i serves seed i mod S, at the learner's port + (i mod S).
            - name: IQRL_ACTOR_INDEX
              valueFrom:
                fieldRef:
                  fieldPath: metadata.labels['apps.kubernetes.io/pod-index']
            # The CA that signed the learner's certificate (for the name iqrl-learner).
            - name: IQRL_TLS_CA
              value: /etc/iqrl/tls/ca.pem
            # Prometheus metrics, plain HTTP.
            - name: IQRL_METRICS_LISTEN
              value: 0.0.0.0:9465
          ports:
            - name: metrics
              containerPort: 9465
          resources:
            requests:
              cpu: "4"
              memory: 4Gi
            limits:
              memory: 8Gi
          volumeMounts:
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
        # Only the CA certificate: actors never see the learner's key.
        - name: tls
          secret:
            secretName: iqrl-tls
            defaultMode: 0440
            items:
              - key: ca.pem
                path: ca.pem
