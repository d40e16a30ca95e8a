# >>> PLACEHOLDER VALUES — REPLACE BEFORE ANY REAL DEPLOYMENT <<<
# Every value below is a placeholder. In production create this Secret out of band (External Secrets,
# Sealed Secrets, SOPS, or `kubectl create secret generic onepose-secrets --from-literal=...`) and drop
# secret.yaml from kustomization.yaml; on AWS prefer IRSA / Pod Identity over static S3 keys.
apiVersion: v1
kind: Secret
metadata:
  name: onepose-secrets
  namespace: onepose
  labels:
    app.kubernetes.io/part-of: onepose
type: Opaque
stringData:
  # Comma-separated bearer tokens accepted by the mapper and the localizer (empty disables auth).
  ONEPOSE_AUTH_TOKENS: "REPLACE-ME-token-1,REPLACE-ME-token-2"
  AWS_ACCESS_KEY_ID: "REPLACE-ME-access-key-id"
  AWS_SECRET_ACCESS_KEY: "REPLACE-ME-secret-access-key"
