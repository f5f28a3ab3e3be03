apiVersion: v1
kind: Service
metadata:
  name: sdpgd
  labels: {app.kubernetes.io/name: sdpgd}
spec:
  selector: {app.kubernetes.io/name: sdpgd}
  ports:
    - {name: http, port: 8080, targetPort: http}
    # gRPC is HTTP/2: with several replicas use an L7 (HTTP/2-aware) ingress or a client-side
    # balancer so that one long-lived connection does not pin every call to one pod.
    - {name: grpc, port: 50051, targetPort: grpc, appProtocol: kubernetes.io/h2c}
