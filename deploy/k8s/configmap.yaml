apiVersion: v1
kind: ConfigMap
metadata:
  name: placemap-config
  labels:
    app.kubernetes.io/name: placemap
data:
  placemap.toml: |
    data = "/data"
    grpc_addr = "0.0.0.0:50051"
    rest_addr = "0.0.0.0:8080"
    max_message_bytes = 67108864
    request_timeout_ms = 30000
    max_inflight = 64

    [batch]
    window_ms = 2.0
    max_batch = 8
    queue = 256

    [service]
    # writes stop (507) while less than this is free on the volume, so
    # that the store never meets a full disk; reads go on
    min_free_mib = 1024

    # TLS for both transports: mount a kubernetes.io/tls Secret at
    # /etc/placemap/tls and uncomment
    # [tls]
    # cert = "/etc/placemap/tls/tls.crt"
    # key = "/etc/placemap/tls/tls.key"
