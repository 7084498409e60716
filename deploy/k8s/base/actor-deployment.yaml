# The actor fleet: each pod steps IQRL_ENVS environments on CPU and streams to the
# learner. Scale during a run with
#   kubectl -n iqrl scale deployment/iqrl-actor --replicas=32
apiVersion: apps/v1
kind: Deployment
metadata:
  name: iqrl-actor
spec:
  replicas: 8
  selector:
    matchLabels:
      app.kubernetes.io/name: iqrl-actor
  template:
    metadata:
      labels:
        app.kubernetes.io/name: iqrl-actor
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
              value: http://iqrl-learner:50051
            - name: IQRL_TOKEN_FILE
              value: /etc/iqrl/token/token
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
      volumes:
        - name: token
          secret:
            secretName: iqrl-token
            defaultMode: 0440
