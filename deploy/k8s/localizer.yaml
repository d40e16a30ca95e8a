# Stateless localizer gRPC server: Localize (unary) and StreamPoses (long-lived bidi streams).
# Replicas are owned by the HorizontalPodAutoscaler (localizer-hpa.yaml): spec.replicas is left out
# on purpose so that re-applying this file does not reset the autoscaled count.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: localizer
  namespace: onepose
  labels:
    app.kubernetes.io/name: onepose
    app.kubernetes.io/component: localizer
    app.kubernetes.io/part-of: onepose
spec:
  revisionHistoryLimit: 5
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0
  selector:
    matchLabels:
      app.kubernetes.io/name: onepose
      app.kubernetes.io/component: localizer
  template:
    metadata:
      labels:
        app.kubernetes.io/name: onepose
        app.kubernetes.io/component: localizer
        app.kubernetes.io/part-of: onepose
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9100"
    spec:
      serviceAccountName: onepose
      automountServiceAccountToken: false
      # preStop 10 s + ONEPOSE_SHUTDOWN_GRACE_S 60 s (the server reports NOT_SERVING, refuses new RPCs
      # and lets open pose streams finish; clients then reconnect to another pod) + 20 s margin.
      terminationGracePeriodSeconds: 90
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: onepose
              app.kubernetes.io/component: localizer
      containers:
        - name: localizer
          image: onepose:0.1.0
          imagePullPolicy: IfNotPresent
          command: ["python", "-m", "services.localizer"]
          envFrom:
            - configMapRef:
                name: onepose-config
            - secretRef:
                name: onepose-secrets
          env:
            - name: ONEPOSE_LOCALIZER_ADDR
              value: "0.0.0.0:50052"
            - name: ONEPOSE_SHUTDOWN_GRACE_S
              value: "60"   # server.stop() grace after SIGTERM; + preStop 10 s < terminationGracePeriodSeconds
            - name: ONEPOSE_LOCALIZER_PROCESSES
              value: "2"            # = CPU request: one server process per CPU on the one port (SO_REUSEPORT)
            - name: OMP_NUM_THREADS
              value: "1"            # per process: the CPU request over the processes
            - name: ONEPOSE_CACHE_BYTES
              value: "1073741824"   # 1 GiB bundle cache per process; 2 x (cache + ~1 GiB) below the memory limit
            - name: ONEPOSE_MAX_STREAMS
              value: "16"           # per process
          ports:
            - name: grpc
              containerPort: 50052
            - name: metrics
              containerPort: 9100
          startupProbe:
            grpc:
              port: 50052
              service: ""
            periodSeconds: 5
            failureThreshold: 60
          # Readiness is the health service "readiness": NOT_SERVING while the object store is unreachable,
          # which takes the pod out of the Services. Startup and liveness ask "" (the process serves RPCs),
          # which a store outage does not touch: only a server that stopped answering is restarted.
          readinessProbe:
            grpc:
              port: 50052
              service: readiness
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          livenessProbe:
            grpc:
              port: 50052
              service: ""
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 6
          lifecycle:
            preStop:
              exec:
                command: ["sleep", "10"]
          resources:
            # The HPA scales on utilization of the CPU request.
            requests:
              cpu: "2"
              memory: 4Gi
            limits:
              cpu: "4"
              memory: 5Gi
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
            sizeLimit: 1Gi
---
# Regular ClusterIP Service: one virtual IP, balanced per TCP connection by kube-proxy. Fine for
# clients that open short connections, for L7 proxies/meshes (which balance per request/stream),
# and for Prometheus. A long-lived HTTP/2 connection through it stays pinned to one pod.
apiVersion: v1
kind: Service
metadata:
  name: localizer
  namespace: onepose
  labels:
    app.kubernetes.io/name: onepose
    app.kubernetes.io/component: localizer
    app.kubernetes.io/part-of: onepose
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: onepose
    app.kubernetes.io/component: localizer
  ports:
    - name: grpc
      port: 50052
      targetPort: grpc
      appProtocol: kubernetes.io/h2c
    - name: metrics
      port: 9100
      targetPort: metrics
---
# Headless Service: DNS returns every ready pod IP, so gRPC clients with the round_robin policy
# (target dns:///localizer-headless.onepose.svc.cluster.local:50052) spread streams over all pods.
apiVersion: v1
kind: Service
metadata:
  name: localizer-headless
  namespace: onepose
  labels:
    app.kubernetes.io/name: onepose
    app.kubernetes.io/component: localizer
    app.kubernetes.io/part-of: onepose
spec:
  clusterIP: None
  publishNotReadyAddresses: false
  selector:
    app.kubernetes.io/name: onepose
    app.kubernetes.io/component: localizer
  ports:
    - name: grpc
      port: 50052
      targetPort: grpc
      appProtocol: kubernetes.io/h2c
