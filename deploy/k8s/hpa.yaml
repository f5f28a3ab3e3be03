apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: sdpgd
  labels: {app.kubernetes.io/name: sdpgd}
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: sdpgd}
  minReplicas: 2
  maxReplicas: 10
  metrics:
    # Solver work is CPU-bound; the queue lives in PostgreSQL, so any replica takes queued jobs.
    - type: Resource
      resource:
        name: cpu
        target: {type: Utilization, averageUtilization: 70}
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 300
