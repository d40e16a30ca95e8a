# Voluntary disruptions (node drains, upgrades) take down at most one localizer pod at a time.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: localizer
  namespace: onepose
  labels:
    app.kubernetes.io/name: onepose
    app.kubernetes.io/component: localizer
    app.kubernetes.io/part-of: onepose
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: onepose
      app.kubernetes.io/component: localizer
