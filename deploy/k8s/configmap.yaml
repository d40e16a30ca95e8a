# Configuration shared by the mapper, the mapping workers and the localizer (environment variables only).
# Per-process settings (listen address, threads, cache size, stream limit) are set in each Deployment.
# Credentials and auth tokens live in the Secret onepose-secrets (secret.yaml), never here.
apiVersion: v1
kind: ConfigMap
metadata:
  name: onepose-config
  namespace: onepose
  labels:
    app.kubernetes.io/part-of: onepose
data:
  # Bundle store. AWS S3: keep ONEPOSE_S3_ENDPOINT empty. MinIO / other S3: e.g. http://minio.minio:9000
  ONEPOSE_STORE: "s3://onepose-bundles/prod"
  ONEPOSE_S3_ENDPOINT: ""
  AWS_DEFAULT_REGION: "us-east-1"
  # Mapping job queue (RQ). The in-cluster Redis of redis.yaml; point at a managed Redis in production.
  ONEPOSE_QUEUE: "redis://redis:6379/0"
  ONEPOSE_METRICS_PORT: "9100"
  ONEPOSE_MAX_MESSAGE_BYTES: "8388608"   # 8 MiB per gRPC message
  ONEPOSE_LOG_LEVEL: "INFO"
  # Limits (these values are the services' defaults; see services/common/config.py for all variables).
  ONEPOSE_MAX_SCAN_FRAMES: "2000"
  ONEPOSE_MAX_SCAN_BYTES: "2147483648"  # 2 GiB per uploaded scan
  ONEPOSE_VERSION_TTL_S: "2"            # how long a localizer trusts its view of an object's published version
  ONEPOSE_JOB_RETRIES: "2"
  ONEPOSE_JOB_TIMEOUT_S: "3600"
