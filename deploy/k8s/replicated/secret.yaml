# The database's URL. With CloudNativePG, its cluster's generated
# <cluster>-app Secret holds a `uri` key: point secretKeyRef at that
# instead. Create it from your vault rather than applying this file:
#   kubectl create secret generic placemap-db \
#     --from-literal=url='postgres://placemap:PASSWORD@db.example:5432/placemap?sslmode=require'
apiVersion: v1
kind: Secret
metadata:
  name: placemap-db
  labels:
    app.kubernetes.io/name: placemap-replicated
type: Opaque
stringData:
  url: "postgres://placemap:replace-me@placemap-db-rw:5432/placemap?sslmode=require"
