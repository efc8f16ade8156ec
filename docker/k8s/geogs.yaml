# GeoGS on Kubernetes: one GPU per pod, gRPC and REST on one port (--http same), readiness =
# free session capacity (/readyz answers 503 at --max-sessions or while draining), SIGTERM
# drains within terminationGracePeriodSeconds, sessions on a persistent volume. A session lives
# in one pod's memory: route all of its calls to that pod (envoy.yaml: ring hash on the
# x-session-id header, which CreateSession returns and clients send on every later call, or
# on the id in a REST path).
apiVersion: v1
kind: Secret
metadata:
  name: geogs
type: Opaque
stringData:
  api-key: change-me-to-a-long-random-secret
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: geogs
spec:
  serviceName: geogs-pods
  replicas: 2
  selector:
    matchLabels: {app: geogs}
  template:
    metadata:
      labels: {app: geogs}
    spec:
      # Drain (--drain-timeout-s 10) plus finishing the pod's open sessions.
      terminationGracePeriodSeconds: 120
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      containers:
        - name: geogs
          image: geogs:latest
          args: ["serve", "--grpc", "0.0.0.0:50051", "--http", "same", "--data-dir", "/data/sessions", "--drain-timeout-s", "10", "--max-sessions", "4"]
          env:
            - name: GEOGS_API_KEY
              valueFrom:
                secretKeyRef: {name: geogs, key: api-key}
            - name: NVIDIA_DRIVER_CAPABILITIES
              value: graphics,compute,utility
          ports:
            - {name: grpc, containerPort: 50051}
          resources:
            limits:
              nvidia.com/gpu: 1
          readinessProbe:
            httpGet: {path: /readyz, port: 50051}
            periodSeconds: 5
            failureThreshold: 1
          livenessProbe:
            httpGet: {path: /healthz, port: 50051}
            periodSeconds: 15
            failureThreshold: 4
          volumeMounts:
            - {name: data, mountPath: /data}
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: [ReadWriteOnce]
        resources:
          requests:
            storage: 50Gi
---
# Headless: Envoy resolves every pod and hashes sessions onto them.
apiVersion: v1
kind: Service
metadata:
  name: geogs-pods
spec:
  clusterIP: None
  # Envoy must still reach a full or draining pod for the sessions it holds.
  publishNotReadyAddresses: true
  selector: {app: geogs}
  ports:
    - {name: grpc, port: 50051, targetPort: 50051, appProtocol: kubernetes.io/h2c}
