apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: sdpgd
  labels: {app.kubernetes.io/name: sdpgd}
spec:
  minAvailable: 1
  selector:
    matchLabels: {app.kubernetes.io/name: sdpgd}
