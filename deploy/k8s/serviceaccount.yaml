# The services never talk to the Kubernetes API: no token is mounted.
apiVersion: v1
kind: ServiceAccount
metadata:
  name: onepose
  namespace: onepose
  labels:
    app.kubernetes.io/part-of: onepose
automountServiceAccountToken: false
