# Mapper gRPC server: scan uploads (one client stream each), object/job queries; it enqueues mapping jobs
# on Redis and keeps everything else in the object store, so replicas are interchangeable.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: mapper
  namespace: onepose
  labels:
    app.kubernetes.io/name: onepose
    app.kubernetes.io/component: mapper
    app.kubernetes.io/part-of: onepose
spec:
  replicas: 2
  revisionHistoryLimit: 5
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0
  selector:
    matchLabels:
      app.kubernetes.io/name: onepose
      app.kubernetes.io/component: mapper
  template:
    metadata:
      labels:
        app.kubernetes.io/name: onepose
        app.kubernetes.io/component: mapper
        app.kubernetes.io/part-of: onepose
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9100"
    spec:
      serviceAccountName: onepose
      automountServiceAccountToken: false
      # preStop 10 s + ONEPOSE_SHUTDOWN_GRACE_S 60 s for in-flight uploads to finish + 20 s margin.
      terminationGracePeriodSeconds: 90
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: mapper
          image: onepose:0.1.0
          imagePullPolicy: IfNotPresent
          command: ["python", "-m", "services.mapper"]
          envFrom:
            - configMapRef:
                name: onepose-config
            - secretRef:
                name: onepose-secrets
          env:
            - name: ONEPOSE_MAPPER_ADDR
              value: "0.0.0.0:50051"
            - name: ONEPOSE_SHUTDOWN_GRACE_S
              value: "60"   # server.stop() grace after SIGTERM; + preStop 10 s < terminationGracePeriodSeconds
            - name: OMP_NUM_THREADS
              value: "1"
          ports:
            - name: grpc
              containerPort: 50051
            - name: metrics
              containerPort: 9100
          startupProbe:
            grpc:
              port: 50051
              service: ""
            periodSeconds: 5
            failureThreshold: 60
          # Readiness is the health service "readiness": NOT_SERVING while the object store is unreachable,
          # which takes the pod out of the Services. Startup and liveness ask "" (the process serves RPCs),
          # which a store outage does not touch: only a server that stopped answering is restarted.
          readinessProbe:
            grpc:
              port: 50051
              service: readiness
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          livenessProbe:
            grpc:
              port: 50051
              service: ""
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 6
          lifecycle:
            preStop:
              # Stay up while endpoints and clients drop this pod, then SIGTERM starts the graceful stop.
              exec:
                command: ["sleep", "10"]
          resources:
            requests:
              cpu: 250m
              memory: 512Mi
            limits:
              cpu: "1"
              memory: 2Gi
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
            sizeLimit: 2Gi
---
apiVersion: v1
kind: Service
metadata:
  name: mapper
  namespace: onepose
  labels:
    app.kubernetes.io/name: onepose
    app.kubernetes.io/component: mapper
    app.kubernetes.io/part-of: onepose
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: onepose
    app.kubernetes.io/component: mapper
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: kubernetes.io/h2c
    - name: metrics
      port: 9100
      targetPort: metrics
