# Single Redis for the RQ mapping queue, good for development and small clusters.
# PRODUCTION: use a managed Redis (ElastiCache, Memorystore, Azure Cache) or an HA operator, and point
# ONEPOSE_QUEUE in configmap.yaml at it. This one keeps its append-only file in an emptyDir: queued jobs
# are lost when the pod is rescheduled (published bundles are in the object store and are not).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: redis
  namespace: onepose
  labels:
    app.kubernetes.io/name: onepose
    app.kubernetes.io/component: redis
    app.kubernetes.io/part-of: onepose
spec:
  replicas: 1
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/name: onepose
      app.kubernetes.io/component: redis
  template:
    metadata:
      labels:
        app.kubernetes.io/name: onepose
        app.kubernetes.io/component: redis
        app.kubernetes.io/part-of: onepose
    spec:
      serviceAccountName: onepose
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 999      # the redis user of the official image
        runAsGroup: 1000
        fsGroup: 1000
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: redis
          image: redis:7-alpine
          args: ["--appendonly", "yes", "--save", ""]
          ports:
            - name: redis
              containerPort: 6379
          readinessProbe:
            exec:
              command: ["redis-cli", "ping"]
            periodSeconds: 5
            timeoutSeconds: 3
          livenessProbe:
            tcpSocket:
              port: redis
            initialDelaySeconds: 10
            periodSeconds: 15
          resources:
            requests:
              cpu: 100m
              memory: 256Mi
            limits:
              cpu: 500m
              memory: 512Mi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: data
              mountPath: /data
      volumes:
        - name: data
          emptyDir:
            sizeLimit: 1Gi
---
apiVersion: v1
kind: Service
metadata:
  name: redis
  namespace: onepose
  labels:
    app.kubernetes.io/name: onepose
    app.kubernetes.io/component: redis
    app.kubernetes.io/part-of: onepose
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: onepose
    app.kubernetes.io/component: redis
  ports:
    - name: redis
      port: 6379
      targetPort: redis
