# Expert data on the long-lived RayCluster "corridor" (deploy/k8s/raycluster.yaml).
#
# clusterSelector instead of an own rayClusterSpec: rollouts are CPU work that the shared,
# autoscaling CPU pool already serves (the API server submits its rollouts there too), and
# starting a cluster per rollout would add minutes of pod start-up to every run. KubeRay does
# not delete a selected cluster, so shutdownAfterJobFinishes stays false here.
#
# The entrypoint runs on the Ray head (the driver: the rollout coordinator, which writes the
# manifest); the actors run on the "cpu" workers and write their shards; both see the same
# /data. `--address auto` joins the cluster the driver runs in -- without it the rollout would
# start an embedded Ray inside the head pod.
#
# The submitter pod (K8sJobMode: a Kubernetes Job that runs `ray job submit` against the head's
# job server) is given as submitterPodTemplate only to give it Ray's cluster token, RAY_AUTH_TOKEN
# from the Secret corridor-ray-auth-token: the job server refuses a submission without it. KubeRay
# fills in the command from entrypoint (and RAY_DASHBOARD_ADDRESS) itself.
#
# EDIT: the dataset name in --out (a new directory: an existing dataset is refused), --steps,
# --workers (at most the cluster's CPUs for one CPU per actor), --seed; the submitter's image is
# the RayCluster's.
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: rollout-expert-100k
  labels:
    app.kubernetes.io/name: corridor
    app.kubernetes.io/component: rollout
spec:
  clusterSelector:
    ray.io/cluster: corridor
  submissionMode: K8sJobMode
  entrypoint: >-
    corridor rollout --policy deadly-corridor-appo --steps 100000 --workers 8 --envs-per-worker 4
    --seed 0 --address auto --out /data/datasets/expert-100k
  shutdownAfterJobFinishes: false
  # Give up after 6 hours.
  activeDeadlineSeconds: 21600
  submitterPodTemplate:
    metadata:
      labels:
        app.kubernetes.io/name: corridor
        app.kubernetes.io/component: rollout-submitter
    spec:
      restartPolicy: Never
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
      containers:
        - name: ray-job-submitter
          image: registry.example.com/corridor:cpu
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
