apiVersion: apps/v1
kind: Deployment
metadata:
  name: sdpgd
  labels: {app.kubernetes.io/name: sdpgd}
spec:
  replicas: 2
  selector:
    matchLabels: {app.kubernetes.io/name: sdpgd}
  strategy:
    type: RollingUpdate
    rollingUpdate: {maxSurge: 1, maxUnavailable: 0}
  template:
    metadata:
      labels: {app.kubernetes.io/name: sdpgd}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: "/metrics"
    spec:
      # Longer than SDPGD_SHUTDOWN_GRACE_S: running jobs finish or are re-queued before the kill.
      terminationGracePeriodSeconds: 45
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      containers:
        - name: sdpgd
          image: sdpgd:latest
          args: ["serve"]
          ports:
            - {name: http, containerPort: 8080}
            - {name: grpc, containerPort: 50051}
          envFrom:
            - configMapRef: {name: sdpgd-config}
            - secretRef: {name: sdpgd-secret}
          readinessProbe:
            httpGet: {path: /readyz, port: http}
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            httpGet: {path: /healthz, port: http}
            initialDelaySeconds: 10
            periodSeconds: 10
            failureThreshold: 3
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {memory: 8Gi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
          volumeMounts:
            - {name: data, mountPath: /var/lib/sdpgd/data}
      volumes:
        - name: data
          emptyDir: {}
