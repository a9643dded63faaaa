# Stateless posebank replicas: objects, the build queue and change notices in PostgreSQL (the Secret's
# database-url), banks on the shared volume. Each replica serves every ready object and builds one object at a
# time from the shared queue.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: posebank
  labels:
    app.kubernetes.io/name: posebank
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: posebank
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: posebank
    spec:
      # SIGTERM hands a running build back to the queue at once; uvicorn drains requests for up to 10 s.
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001  # the Dockerfile's posebank user
        fsGroup: 10001
      containers:
        - name: posebank
          image: posebank:0.1.0  # docker build -t posebank:0.1.0 . (the Dockerfile at the repository root)
          imagePullPolicy: IfNotPresent
          ports:
            - name: http
              containerPort: 8000
          envFrom:
            - configMapRef:
                name: posebank-config
          env:
            - name: POSEBANK_DATABASE_URL
              valueFrom:
                secretKeyRef:
                  name: posebank-secrets
                  key: database-url
            - name: POSEBANK_ADMIN_TOKEN
              valueFrom:
                secretKeyRef:
                  name: posebank-secrets
                  key: admin-token
            - name: POSEBANK_API_KEY
              valueFrom:
                secretKeyRef:
                  name: posebank-secrets
                  key: api-key
                  optional: true
            # The S3 bank store's credentials, if any (boto3's standard variables; empty = look further).
            - name: AWS_ACCESS_KEY_ID
              valueFrom:
                secretKeyRef:
                  name: posebank-secrets
                  key: aws-access-key-id
                  optional: true
            - name: AWS_SECRET_ACCESS_KEY
              valueFrom:
                secretKeyRef:
                  name: posebank-secrets
                  key: aws-secret-access-key
                  optional: true
          # 503 until the model and every ready object's bank are loaded, so a new replica gets no traffic
          # before it can answer for every object.
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 6
          # Loading many banks takes a while (docs/scaling.md); liveness waits for the first answer.
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 5
            failureThreshold: 60
          resources:
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              memory: 8Gi
          volumeMounts:
            - name: banks
              mountPath: /data
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
      volumes:
        - name: banks
          persistentVolumeClaim:
            claimName: posebank-banks
