apiVersion: v1
kind: Service
metadata:
  name: posebank
  labels:
    app.kubernetes.io/name: posebank
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: posebank
  ports:
    - name: http
      port: 80
      targetPort: http
