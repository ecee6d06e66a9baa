# N stateless replicas over one PostgreSQL (kubectl apply -f
# deploy/k8s/replicated/). The database itself is not ours to run: use a
# managed one (RDS, Cloud SQL, Azure Database) or the CloudNativePG
# operator (https://cloudnative-pg.io), and put its URL in the
# placemap-db Secret. Each replica holds the indexes of the maps it
# serves in memory and follows the others through the database's change
# feed, so any replica answers for any map within 2 s of its upload.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: placemap-replicated
  labels:
    app.kubernetes.io/name: placemap-replicated
spec:
  replicas: 3
  selector:
    matchLabels:
      app.kubernetes.io/name: placemap-replicated
  strategy:
    type: RollingUpdate
    rollingUpdate:
      # a new replica must load its indexes and pass /readyz first
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: placemap-replicated
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
      terminationGracePeriodSeconds: 60
      containers:
        - name: placemap
          image: placemap:0.1.0
          imagePullPolicy: IfNotPresent
          args: ["serve", "--config", "/etc/placemap/placemap.toml"]
          ports:
            - name: rest
              containerPort: 8080
            - name: grpc
              containerPort: 50051
          env:
            - name: PLACEMAP_STORE
              valueFrom:
                secretKeyRef:
                  name: placemap-db
                  key: url
            - name: PLACEMAP_STORE_READ_URL
              valueFrom:
                secretKeyRef:
                  name: placemap-db
                  key: read-url
                  optional: true
            - name: PLACEMAP_ADMIN_KEYS
              valueFrom:
                secretKeyRef:
                  name: placemap-keys
                  key: admin-keys
            - name: PLACEMAP_READ_KEYS
              valueFrom:
                secretKeyRef:
                  name: placemap-keys
                  key: read-keys
          livenessProbe:
            httpGet:
              path: /healthz
              port: rest
            initialDelaySeconds: 5
            periodSeconds: 10
          readinessProbe:
            # the server listens only once its indexes are loaded and the
            # database answered; it stays ready while the database is away
            # (loaded maps relocalize from memory; writes answer 503)
            httpGet:
              path: /readyz
              port: rest
            periodSeconds: 5
          startupProbe:
            httpGet:
              path: /healthz
              port: rest
            periodSeconds: 2
            failureThreshold: 90
          resources:
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              cpu: "4"
              memory: 8Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: scratch
              mountPath: /data
            - name: config
              mountPath: /etc/placemap
              readOnly: true
      volumes:
        # nothing durable is kept on the pod: the maps are in the database
        - name: scratch
          emptyDir: {}
        - name: config
          configMap:
            name: placemap-replicated-config
---
apiVersion: v1
kind: ConfigMap
metadata:
  name: placemap-replicated-config
  labels:
    app.kubernetes.io/name: placemap-replicated
data:
  placemap.toml: |
    grpc_addr = "0.0.0.0:50051"
    rest_addr = "0.0.0.0:8080"
    max_message_bytes = 67108864
    request_timeout_ms = 30000
    max_inflight = 64

    [store]
    # url comes from the placemap-db Secret (PLACEMAP_STORE)
    cache_mib = 1024
    pool_size = 16

    [batch]
    window_ms = 2.0
    max_batch = 8
    queue = 256

    [service]
    # a replica group serving one region's maps only: uncomment
    # maps = ["eu-*"]
---
apiVersion: v1
kind: Service
metadata:
  name: placemap-replicated
  labels:
    app.kubernetes.io/name: placemap-replicated
spec:
  selector:
    app.kubernetes.io/name: placemap-replicated
  ports:
    - name: rest
      port: 8080
      targetPort: rest
      protocol: TCP
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      # gRPC is HTTP/2: balance per request (a mesh, or a gRPC-aware
      # ingress), or one long-lived client connection pins one replica
      appProtocol: grpc
