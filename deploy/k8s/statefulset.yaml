# One replica: the sled store is embedded and single-writer, so the map
# lives on the pod's own volume (a PersistentVolumeClaim per replica).
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: placemap
  labels:
    app.kubernetes.io/name: placemap
spec:
  serviceName: placemap
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: placemap
  template:
    metadata:
      labels:
        app.kubernetes.io/name: placemap
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      # SIGTERM drains requests and flushes the store; give it time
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
            httpGet:
              path: /readyz
              port: rest
            periodSeconds: 5
          startupProbe:
            # the index is rebuilt from the store before the server listens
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
            - name: data
              mountPath: /data
            - name: config
              mountPath: /etc/placemap
              readOnly: true
      volumes:
        - name: config
          configMap:
            name: placemap-config
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 50Gi
