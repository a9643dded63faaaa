apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: posebank
  labels:
    app.kubernetes.io/name: posebank
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: posebank
