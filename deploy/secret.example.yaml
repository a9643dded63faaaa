# An example only: create the real Secret out of band (kubectl create secret generic posebank-secrets
# --from-literal=database-url=... --from-literal=admin-token=...), never commit real values.
apiVersion: v1
kind: Secret
metadata:
  name: posebank-secrets
  labels:
    app.kubernetes.io/name: posebank
type: Opaque
stringData:
  # PostgreSQL is an external dependency (a managed database or an operator's cluster); posebank creates its
  # tables on first start. One database per posebank installation.
  database-url: postgresql://posebank:CHANGE-ME@postgres.example.internal:5432/posebank
  admin-token: CHANGE-ME
  # Optional: set to require an API key on POST /pose.
  api-key: ""
  # Optional: the S3 bank store's credentials (POSEBANK_BANK_STORE_URL in configmap.yaml), read by boto3 as
  # AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY; leave empty to use a pod role instead.
  aws-access-key-id: ""
  aws-secret-access-key: ""
