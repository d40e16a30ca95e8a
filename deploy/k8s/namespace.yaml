apiVersion: v1
kind: Namespace
metadata:
  name: onepose
  labels:
    app.kubernetes.io/part-of: onepose
    # Pods here run as non-root with a read-only root filesystem and no capabilities.
    pod-security.kubernetes.io/enforce: restricted
    pod-security.kubernetes.io/warn: restricted
