# The corridor API server (`corridor serve`, the image's CMD): a Deployment and its Service.
#
# It runs its jobs on the RayCluster "corridor" (deploy/k8s/raycluster.yaml) through the Ray
# client at ray://corridor-head-svc:10001 (KubeRay's head Service is <cluster-name>-head-svc; in
# another namespace use corridor-head-svc.NAMESPACE.svc.cluster.local). The API image and the
# cluster's image must be the same build: the Ray client needs the cluster's Ray and Python.
#
# Bearer tokens come from the Secret corridor-api-tokens, key "tokens" (a JSON object
# token -> "read" | "write"); create it before applying this file (see deploy/README.md or
# deploy/k8s/examples/secret-tokens.yaml).
# Ray's cluster token comes from the Secret corridor-ray-auth-token, key "token", as RAY_AUTH_TOKEN
# (deploy/k8s/examples/secret-ray-auth-token.yaml), the same Secret every Ray pod reads.
#
# EDIT: image, resources.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: corridor-api
  labels:
    app.kubernetes.io/name: corridor
    app.kubernetes.io/component: api
spec:
  # Exactly one replica. The server's scheduler runs inside the process: with two replicas every
  # schedule would fire twice. The SQLite database (/data/corridor.db) also wants one writer.
  # Recreate, not RollingUpdate: an update stops the old pod before the new one starts, so two
  # servers never run side by side even for a moment.
  replicas: 1
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/name: corridor
      app.kubernetes.io/component: api
  template:
    metadata:
      labels:
        app.kubernetes.io/name: corridor
        app.kubernetes.io/component: api
    spec:
      # No <SERVICE>_PORT / <SERVICE>_SERVICE_HOST variables: a Service whose name starts with
      # "corridor" would otherwise inject CORRIDOR_* variables next to the real settings.
      enableServiceLinks: false
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: api
          image: registry.example.com/corridor:cpu
          imagePullPolicy: IfNotPresent
          ports:
            - name: http
              containerPort: 8000
          env:
            - name: CORRIDOR_HOST
              value: 0.0.0.0
            - name: CORRIDOR_PORT
              value: "8000"
            - name: CORRIDOR_HOME
              value: /data
            - name: CORRIDOR_RAY_ADDRESS
              value: ray://corridor-head-svc:10001
            - name: CORRIDOR_MAX_RUNNING_JOBS
              value: "2"
            - name: CORRIDOR_TOKENS
              valueFrom:
                secretKeyRef:
                  name: corridor-api-tokens
                  key: tokens
            # Ray's cluster token: the Ray client sends it to the head (deploy/k8s/examples/secret-ray-auth-token.yaml).
            - name: RAY_AUTH_TOKEN
              valueFrom:
                secretKeyRef:
                  name: corridor-ray-auth-token
                  key: token
          resources:
            requests:
              cpu: 500m
              memory: 1Gi
            limits:
              cpu: "2"
              memory: 4Gi
          # Start-up imports torch and connects to Ray: up to 2 minutes before liveness applies.
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 5
            failureThreshold: 24
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop:
                - ALL
          volumeMounts:
            - name: data
              mountPath: /data
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: corridor-data
---
apiVersion: v1
kind: Service
metadata:
  name: corridor-api
  labels:
    app.kubernetes.io/name: corridor
    app.kubernetes.io/component: api
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: corridor
    app.kubernetes.io/component: api
  ports:
    - name: http
      port: 8000
      targetPort: http
