apiVersion: v1
kind: Secret
metadata:
  name: sdpgd-secret
  labels: {app.kubernetes.io/name: sdpgd}
type: Opaque
stringData:
  # Replace both before applying (or manage them with your secret store).
  SDPGD_DATABASE_URL: "postgres://sdpgd:change-me@postgres:5432/sdpgd"
  SDPGD_AUTH_TOKEN: "change-me"
