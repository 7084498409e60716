# The eval-role actors: deterministic evaluation episodes whose returns the learner
# writes to eval.csv. One per seed: with IQRL_SEEDS=1,2,3 in run.env set replicas to 3
# (pod i evaluates seed i mod S).
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: iqrl-evaluator
spec:
  replicas: 1
  podManagementPolicy: Parallel
  selector:
    matchLabels:
      app.kubernetes.io/name: iqrl-evaluator
  template:
    metadata:
      labels:
        app.kubernetes.io/name: iqrl-evaluator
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
        - name: evaluator
          image: iqrl-actor
          command: ["/opt/iqrl/deploy/bin/actor-start"]
          envFrom:
            - configMapRef:
                name: iqrl-run
          env:
            - name: IQRL_ROLE
              value: eval
            - name: IQRL_ENVS
              value: "1"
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
              cpu: "1"
              memory: 2Gi
            limits:
              memory: 4Gi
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
