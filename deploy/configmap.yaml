# Settings every replica shares (POSEBANK_* environment variables, service/config.py). Secrets are in
# secret.example.yaml's Secret, never here.
apiVersion: v1
kind: ConfigMap
metadata:
  name: posebank-config
  labels:
    app.kubernetes.io/name: posebank
data:
  POSEBANK_HOST: "0.0.0.0"
  POSEBANK_PORT: "8000"
  # The shared bank store: the PersistentVolumeClaim mounted here (pvc.yaml) holds every object's mesh and bank.
  POSEBANK_DATA_DIR: /data
  # Optional, instead of a shared volume: an S3 bank store (s3://bucket/prefix) keeps every object's files, and
  # POSEBANK_DATA_DIR is then each replica's own cache (an emptyDir will do; pvc.yaml is not needed). The
  # endpoint is for MinIO, Ceph or another S3-compatible store (empty = AWS). Credentials: the Secret's
  # aws-access-key-id / aws-secret-access-key, or a pod role (IRSA, workload identity). Empty = unset.
  POSEBANK_BANK_STORE_URL: ""
  POSEBANK_S3_ENDPOINT_URL: ""
  POSEBANK_LOG_LEVEL: INFO
  # A replica that dies mid-build stops renewing its lease; another claims the job this long after.
  POSEBANK_BUILD_LEASE_S: "30"
  POSEBANK_BUILD_MAX_ATTEMPTS: "2"
  # Change notices (LISTEN/NOTIFY) arrive at once; this resync only covers a missed one.
  POSEBANK_SYNC_INTERVAL_S: "30"
  POSEBANK_ORT_INTRA_THREADS: "2"
  # Database connections per replica at most, plus one for change notices: PostgreSQL's max_connections must
  # cover the HPA's maxReplicas x (this + 1).
  POSEBANK_DATABASE_POOL_SIZE: "8"
