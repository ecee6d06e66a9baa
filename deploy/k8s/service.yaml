apiVersion: v1
kind: Service
metadata:
  name: placemap
  labels:
    app.kubernetes.io/name: placemap
spec:
  selector:
    app.kubernetes.io/name: placemap
  ports:
    - name: rest
      port: 8080
      targetPort: rest
      protocol: TCP
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: grpc
