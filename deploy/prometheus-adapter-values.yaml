# Values for the prometheus-community/prometheus-adapter Helm chart: serves the localizer's open-stream gauge
# to the HPA (deploy/k8s/localizer-hpa.yaml) through the custom metrics API.
#   helm install prometheus-adapter prometheus-community/prometheus-adapter -n monitoring \
#     -f deploy/prometheus-adapter-values.yaml --set prometheus.url=http://prometheus-server.monitoring.svc
# Prometheus must scrape the localizer pods (they carry prometheus.io/scrape annotations, port 9100) and keep
# their namespace and pod as labels.
rules:
  default: false
  custom:
    - seriesQuery: 'onepose_active_streams{namespace!="",pod!=""}'
      resources:
        overrides:
          namespace: {resource: namespace}
          pod: {resource: pod}
      name:
        matches: "^onepose_active_streams$"
        as: "onepose_active_streams"
      metricsQuery: "sum(<<.Series>>{<<.LabelMatchers>>}) by (<<.GroupBy>>)"
