# Decision Transformer training on a GPU, in a Ray cluster of its own (KubeRay RayJob, ray.io/v1).
#
# An own rayClusterSpec instead of clusterSelector: the GPU node exists only while the job runs
# (shutdownAfterJobFinishes: true deletes the cluster ttlSecondsAfterFinished after the end),
# and the long-lived CPU cluster needs no GPU worker group.
#
# `corridor train` runs in the driver process itself (no Ray actors). entrypointNumGpus: 1 makes
# Ray start the entrypoint on a node with a free GPU -- the "gpu" worker -- rather than on the
# head, which has no GPU; training then picks CUDA by itself. The per-epoch evaluation plays
# ViZDoom on that worker's CPUs (entrypointNumCpus).
#
# The data is read from, and the run written to, the shared claim corridor-data
# (deploy/k8s/pvc.yaml) at /data; --data is the dataset deploy/k8s/rayjob-rollout.yaml writes.
# --out is a run folder under /data/runs, not the server's /data/models (its catalog lists only
# models that have a card.json, and `corridor models import` refuses a model whose folder exists).
# Once the job has succeeded, the server serves the run after
#   kubectl exec deploy/corridor-api -- corridor models import /data/runs/msat-standard-s0 \
#     --name msat-standard-s0 --home /data
#
# Every pod of its cluster, and the submitter pod (`ray job submit`, given as submitterPodTemplate
# for this alone), gets Ray's cluster token RAY_AUTH_TOKEN from the Secret corridor-ray-auth-token.
#
# Head and worker use the same image: every node of one Ray cluster must run the same Ray and
# Python. EDIT: image (built from deploy/Dockerfile with CUDA torch wheels, see deploy/README.md),
# --out (a new run directory), the GPU node's toleration/nodeSelector. rayVersion is the Ray the
# image pins (RAY_VERSION in deploy/Dockerfile, as in constraints-cpu.txt).
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: train-msat-standard-s0
  labels:
    app.kubernetes.io/name: corridor
    app.kubernetes.io/component: training
spec:
  submissionMode: K8sJobMode
  entrypoint: >-
    corridor train --data /data/datasets/expert-100k --out /data/runs/msat-standard-s0
    --variant msat --pe standard --preset thesis --seed 0
  entrypointNumGpus: 1
  entrypointNumCpus: 4
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 600
  # No retry on a new cluster: a run that wrote a checkpoint only continues with --resume.
  backoffLimit: 0
  # Give up after 24 hours.
  activeDeadlineSeconds: 86400
  submitterPodTemplate:
    metadata:
      labels:
        app.kubernetes.io/name: corridor
        app.kubernetes.io/component: training-submitter
    spec:
      restartPolicy: Never
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
      containers:
        - name: ray-job-submitter
          image: registry.example.com/corridor:cuda
          imagePullPolicy: IfNotPresent
          env:
            - name: RAY_AUTH_TOKEN
              valueFrom:
                secretKeyRef:
                  name: corridor-ray-auth-token
                  key: token
          # what KubeRay gives its default submitter
          resources:
            requests:
              cpu: 500m
              memory: 200Mi
            limits:
              cpu: "1"
              memory: 1Gi
          securityContext:
            allowPrivilegeEscalation: false
  rayClusterSpec:
    rayVersion: "2.61.0"
    headGroupSpec:
      rayStartParams:
        num-cpus: "0"
        dashboard-host: "0.0.0.0"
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
              image: registry.example.com/corridor:cuda
              imagePullPolicy: IfNotPresent
              env:
                - name: RAY_AUTH_TOKEN
                  valueFrom:
                    secretKeyRef:
                      name: corridor-ray-auth-token
                      key: token
              ports:
                - name: gcs-server
                  containerPort: 6379
                - name: dashboard
                  containerPort: 8265
                - name: client
                  containerPort: 10001
              resources:
                requests:
                  cpu: "1"
                  memory: 4Gi
                limits:
                  cpu: "1"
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
            - name: dshm
              emptyDir:
                medium: Memory
                sizeLimit: 512Mi
    workerGroupSpecs:
      - groupName: gpu
        replicas: 1
        minReplicas: 1
        maxReplicas: 1
        rayStartParams:
          num-gpus: "1"
          object-store-memory: "268435456"
        template:
          metadata:
            labels:
              app.kubernetes.io/name: corridor
              app.kubernetes.io/component: ray-worker-gpu
          spec:
            securityContext:
              runAsNonRoot: true
              runAsUser: 10001
              runAsGroup: 10001
              fsGroup: 10001
            # EDIT: how your GPU nodes are tainted/labelled (this is the common nvidia.com/gpu taint).
            tolerations:
              - key: nvidia.com/gpu
                operator: Exists
                effect: NoSchedule
            containers:
              - name: ray-worker
                image: registry.example.com/corridor:cuda
                imagePullPolicy: IfNotPresent
                env:
                  - name: RAY_AUTH_TOKEN
                    valueFrom:
                      secretKeyRef:
                        name: corridor-ray-auth-token
                        key: token
                resources:
                  requests:
                    cpu: "8"
                    memory: 32Gi
                    nvidia.com/gpu: 1
                  limits:
                    cpu: "8"
                    memory: 32Gi
                    nvidia.com/gpu: 1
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
                  sizeLimit: 4Gi
