apiVersion: v1
kind: ConfigMap
metadata:
  name: sdpgd-config
  labels: {app.kubernetes.io/name: sdpgd}
data:
  SDPGD_HTTP_ADDR: "0.0.0.0:8080"
  SDPGD_GRPC_ADDR: "0.0.0.0:50051"
  SDPGD_DATA_DIR: "/var/lib/sdpgd/data"
  SDPGD_WORKERS: "2"
  SDPGD_MAX_QUEUED: "1000"
  SDPGD_JOB_TIME_LIMIT_S: "3600"
  SDPGD_MAX_ATTEMPTS: "3"
  SDPGD_SHUTDOWN_GRACE_S: "30"
  OPENBLAS_NUM_THREADS: "1"
  RUST_LOG: "info"
