# vla-serve for a fleet of robots sharing replicas.
#   kubectl apply -f deploy/k8s.yaml
# Robots call vla-serve.<namespace>.svc:50051 (gRPC) or :8000 (REST). Readiness uses the
# gRPC health service, which reports SERVING once every model has loaded; a pod that is
# still loading receives no traffic. Checkpoints come from the `vla-models` volume claim.
apiVersion: v1
kind: ConfigMap
metadata:
  name: vla-serve-config
  labels: {app: vla-serve}
data:
  vla-serve.toml: |
    [server]
    rest_addr = "0.0.0.0:8000"
    grpc_addr = "0.0.0.0:50051"

    [limits]
    max_request_bytes = 16777216
    queue_depth = 32
    max_batch = 4
    batch_wait_ms = 2
    default_deadline_ms = 10000

    [[models]]
    name = "oft-libero-spatial"
    family = "openvla-oft"
    checkpoint = "hf://moojink/openvla-7b-oft-finetuned-libero-spatial"
    dtype = "bf16"
    device = "cuda"
    unnorm_key = "libero_spatial_no_noops"
    num_images = 2

    [models.uaor]
    gamma = 0.75
    alpha = 0.05
    trigger = "entropy"
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: vla-serve
  labels: {app: vla-serve}
spec:
  replicas: 2
  selector:
    matchLabels: {app: vla-serve}
  template:
    metadata:
      labels: {app: vla-serve}
    spec:
      # Longer than the server's 15 s drain, so SIGTERM finishes in-flight chunks.
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      containers:
        - name: vla-serve
          image: vla-serve:cuda
          imagePullPolicy: IfNotPresent
          env:
            - name: VLA_SERVE_CONFIG
              value: /config/vla-serve.toml
            - name: HF_HOME
              value: /models/hf
            - name: XDG_CACHE_HOME
              value: /tmp/cache
          ports:
            - {name: rest, containerPort: 8000}
            - {name: grpc, containerPort: 50051}
          startupProbe:            # model download and load: up to 30 min
            grpc: {port: 50051}
            periodSeconds: 10
            failureThreshold: 180
          readinessProbe:
            grpc: {port: 50051}
            periodSeconds: 5
          livenessProbe:
            httpGet: {path: /healthz, port: rest}
            periodSeconds: 10
            failureThreshold: 3
          resources:
            requests: {cpu: "4", memory: 24Gi}
            limits: {memory: 32Gi, nvidia.com/gpu: 1}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: config, mountPath: /config, readOnly: true}
            - {name: models, mountPath: /models}
            - {name: tmp, mountPath: /tmp}
      volumes:
        - name: config
          configMap: {name: vla-serve-config}
        - name: models
          persistentVolumeClaim: {claimName: vla-models}
        - name: tmp
          emptyDir: {}
---
apiVersion: v1
kind: Service
metadata:
  name: vla-serve
  labels: {app: vla-serve}
spec:
  selector: {app: vla-serve}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc, appProtocol: grpc}
    - {name: rest, port: 8000, targetPort: rest, appProtocol: http}
