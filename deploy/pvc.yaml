# The shared bank store. Every replica mounts the same volume, so its storage class must offer ReadWriteMany
# (NFS, CephFS, Amazon EFS, Azure Files, Filestore...). Banks are written to a temp file and renamed into place,
# which such file systems make atomic within a folder. Size it from docs/scaling.md (disk per object of the
# template set in use).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: posebank-banks
  labels:
    app.kubernetes.io/name: posebank
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 50Gi
