# The long-lived Ray cluster "corridor" (KubeRay RayCluster, ray.io/v1).
#
# - head: GCS, dashboard/job server (8265), Ray client server (10001). num-cpus "0": no actor that
#   asks for a CPU (no rollout actor) is scheduled here; drivers run here (RayJob entrypoints, and
#   the Ray client's server-side driver of the API pod), and so may the API server's job actors:
#   services/jobs.py starts them with num_cpus 0, so they land on any node, this head included.
# - workerGroupSpecs "cpu": rollout actors (ViZDoom + batched policy inference on CPU); the
#   in-tree autoscaler moves it between minReplicas and maxReplicas.
# - every pod mounts the shared claim corridor-data (deploy/k8s/pvc.yaml) at /data.
# - every pod has RAY_AUTH_TOKEN from the Secret corridor-ray-auth-token (Ray's token
#   authentication; deploy/k8s/examples/secret-ray-auth-token.yaml): create it before this file.
#
# KubeRay names the head Service "<metadata.name>-head-svc": here corridor-head-svc, which
# deploy/k8s/api.yaml reaches at ray://corridor-head-svc:10001 and deploy/k8s/rayjob-rollout.yaml
# selects with ray.io/cluster: corridor.
#
# Rollout actors are sized from the CPUs the cluster has when a rollout starts
# (num_cpus = min(1, cluster CPUs / --workers)), so a rollout does not make the autoscaler add
# nodes beyond what is there: raise replicas (or minReplicas) to the capacity a large rollout
# should use; the autoscaler removes idle workers again after idleTimeoutSeconds.
#
# EDIT: image (the image built from deploy/Dockerfile, pushed to your registry), resources, replica
# bounds. rayVersion is the Ray the image pins (RAY_VERSION in deploy/Dockerfile, as in
# constraints-cpu.txt; tests/deploy checks they agree): change them together.
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: corridor
  labels:
    app.kubernetes.io/name: corridor
    app.kubernetes.io/component: ray
spec:
  rayVersion: "2.61.0"
  enableInTreeAutoscaling: true
  autoscalerOptions:
    upscalingMode: Default
    idleTimeoutSeconds: 300
    resources:
      requests:
        cpu: 250m
        memory: 512Mi
      limits:
        cpu: 500m
        memory: 512Mi
  headGroupSpec:
    serviceType: ClusterIP
    # rayStartParams values are strings (the CRD field is map[string]string).
    rayStartParams:
      num-cpus: "0"
      dashboard-host: "0.0.0.0"
      # Object store capped as in the embedded ray.init (256 MiB): episodes are ~2 MB, the
      # policy weights ~12 MB; Ray's default (30% of the pod's memory) is far more than needed.
      object-store-memory: "268435456"
    template:
      metadata:
        labels:
          app.kubernetes.io/name: corridor
          app.kubernetes.io/component: ray-head
      spec:
        securityContext:
          runAsNonRoot: true
          runAsUser: 10001
          runAsGroup: 10001
          fsGroup: 10001
        containers:
          - name: ray-head
            image: registry.example.com/corridor:cpu
            imagePullPolicy: IfNotPresent
            ports:
              - name: gcs-server
                containerPort: 6379
              - name: dashboard
                containerPort: 8265
              - name: client
                containerPort: 10001
              - name: metrics
                containerPort: 8080
            env:
              - name: CORRIDOR_HOME
                value: /data
              # Ray's cluster token (the Secret of deploy/k8s/examples/secret-ray-auth-token.yaml)
              - name: RAY_AUTH_TOKEN
                valueFrom:
                  secretKeyRef:
                    name: corridor-ray-auth-token
                    key: token
            resources:
              requests:
                cpu: "2"
                memory: 4Gi
              limits:
                cpu: "2"
                memory: 4Gi
            securityContext:
              allowPrivilegeEscalation: false
            volumeMounts:
              - name: data
                mountPath: /data
              - name: dshm
                mountPath: /dev/shm
        volumes:
          - name: data
            persistentVolumeClaim:
              claimName: corridor-data
          # Ray's object store lives in /dev/shm; a pod's default /dev/shm is 64 MiB.
          - name: dshm
            emptyDir:
              medium: Memory
              sizeLimit: 512Mi
  workerGroupSpecs:
    - groupName: cpu
      replicas: 2
      minReplicas: 1
      maxReplicas: 8
      rayStartParams:
        object-store-memory: "268435456"
      template:
        metadata:
          labels:
            app.kubernetes.io/name: corridor
            app.kubernetes.io/component: ray-worker
        spec:
          securityContext:
            runAsNonRoot: true
            runAsUser: 10001
            runAsGroup: 10001
            fsGroup: 10001
          containers:
            - name: ray-worker
              image: registry.example.com/corridor:cpu
              imagePullPolicy: IfNotPresent
              env:
                - name: CORRIDOR_HOME
                  value: /data
                - name: RAY_AUTH_TOKEN
                  valueFrom:
                    secretKeyRef:
                      name: corridor-ray-auth-token
                      key: token
              # 4 CPUs: four rollout actors (one CPU each) per pod.
              resources:
                requests:
                  cpu: "4"
                  memory: 8Gi
                limits:
                  cpu: "4"
                  memory: 8Gi
              securityContext:
                allowPrivilegeEscalation: false
              volumeMounts:
                - name: data
                  mountPath: /data
                - name: dshm
                  mountPath: /dev/shm
          volumes:
            - name: data
              persistentVolumeClaim:
                claimName: corridor-data
            - name: dshm
              emptyDir:
                medium: Memory
                sizeLimit: 512Mi
