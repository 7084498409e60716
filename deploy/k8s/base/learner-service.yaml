# The actors' address of the learner: https://iqrl-learner:50051. Headless, so DNS gives
# the learner pod itself, and only once it is ready (gRPC health SERVING).
apiVersion: v1
kind: Service
metadata:
  name: iqrl-learner
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: iqrl-learner
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: grpc
