# Replace the keys before applying (or create the Secret from your vault):
#   kubectl create secret generic placemap-keys \
#     --from-literal=admin-keys=$(openssl rand -hex 24) --from-literal=read-keys=$(openssl rand -hex 24)
apiVersion: v1
kind: Secret
metadata:
  name: placemap-keys
  labels:
    app.kubernetes.io/name: placemap
type: Opaque
stringData:
  admin-keys: "replace-me-admin"
  read-keys: "replace-me-read"
