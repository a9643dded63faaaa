# More replicas when /pose keeps the CPUs busy. Every replica holds every ready object's bank in memory, so
# replicas add request throughput, not room for more objects (docs/scaling.md).
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: posebank
  labels:
    app.kubernetes.io/name: posebank
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: posebank
  minReplicas: 2
  maxReplicas: 8
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    # A new replica loads every bank before it is ready: scale up promptly, down slowly.
    scaleDown:
      stabilizationWindowSeconds: 300
