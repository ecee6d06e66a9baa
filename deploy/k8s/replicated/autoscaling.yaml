# Relocalization is CPU-bound (UOT, ICP): scale on CPU. The budget keeps
# two replicas up through node drains and rolling updates.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: placemap-replicated
  labels:
    app.kubernetes.io/name: placemap-replicated
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: placemap-replicated
  minReplicas: 2
  maxReplicas: 20
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleDown:
      # a new replica loads every index it serves: do not flap
      stabilizationWindowSeconds: 300
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: placemap-replicated
  labels:
    app.kubernetes.io/name: placemap-replicated
spec:
  minAvailable: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: placemap-replicated
