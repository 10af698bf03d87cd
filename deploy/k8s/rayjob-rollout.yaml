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
# EDIT: the dataset name in --out (a new directory: an existing dataset is refused), --steps,
# --workers (at most the cluster's CPUs for one CPU per actor), --seed.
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
