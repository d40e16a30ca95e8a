# RQ mapping workers: CPU heavy, no port. Each replica runs one mapping job at a time; scale the
# replica count (or use KEDA on the Redis queue length, see deploy/README.md) to the mapping backlog.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: mapper-worker
  namespace: onepose
  labels:
    app.kubernetes.io/name: onepose
    app.kubernetes.io/component: mapper-worker
    app.kubernetes.io/part-of: onepose
spec:
  replicas: 2
  revisionHistoryLimit: 5
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: onepose
      app.kubernetes.io/component: mapper-worker
  template:
    metadata:
      labels:
        app.kubernetes.io/name: onepose
        app.kubernetes.io/component: mapper-worker
        app.kubernetes.io/part-of: onepose
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9100"
    spec:
      serviceAccountName: onepose
      automountServiceAccountToken: false
      # SIGTERM makes RQ finish the running job (warm shutdown). A job still running when this period
      # ends is killed and re-enqueued by a live worker about a minute later (heartbeat expiry), so
      # size the period to the usual mapping job, not the worst case.
      terminationGracePeriodSeconds: 600
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: mapper-worker
          image: onepose:0.1.0
          imagePullPolicy: IfNotPresent
          command: ["python", "-m", "services.mapper.worker"]
          envFrom:
            - configMapRef:
                name: onepose-config
            - secretRef:
                name: onepose-secrets
          env:
            - name: OMP_NUM_THREADS
              value: "2"   # = CPU request
          ports:
            - name: metrics
              containerPort: 9100
          # No gRPC port: alive while the process serves its metrics endpoint.
          livenessProbe:
            httpGet:
              path: /metrics
              port: metrics
            initialDelaySeconds: 30
            periodSeconds: 30
            timeoutSeconds: 5
            failureThreshold: 4
          resources:
            requests:
              cpu: "2"
              memory: 3Gi
            limits:
              cpu: "4"
              memory: 8Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 10Gi   # scan frames and intermediate files of the running job
