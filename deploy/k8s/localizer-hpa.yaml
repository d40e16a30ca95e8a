# Scales the localizer on open streams per pod (onepose_active_streams, served to the HPA by
# prometheus-adapter: deploy/prometheus-adapter-values.yaml) and on CPU (utilization of the 2-CPU request),
# whichever asks for more pods. CPU alone lags stream load: a pod whose streams track uses little CPU per
# stream until their objects are lost and the estimator queue, not the CPU, holds them back. Without the
# adapter the HPA goes on scaling on CPU. Existing streams stay on their pod until the client reconnects;
# see deploy/README.md on spreading long-lived streams after scale-out.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: localizer
  namespace: onepose
  labels:
    app.kubernetes.io/name: onepose
    app.kubernetes.io/component: localizer
    app.kubernetes.io/part-of: onepose
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: localizer
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Pods
      pods:
        metric:
          name: onepose_active_streams
        target:
          type: AverageValue
          averageValue: "4"
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 65
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 30
      selectPolicy: Max
      policies:
        - type: Pods
          value: 2
          periodSeconds: 60
        - type: Percent
          value: 100
          periodSeconds: 60
    scaleDown:
      # Slow: every removed pod cuts its open streams.
      stabilizationWindowSeconds: 300
      selectPolicy: Min
      policies:
        - type: Pods
          value: 1
          periodSeconds: 120
