# Shared storage for datasets and models, mounted at /data in every Ray pod and in the API pod.
#
# ReadWriteMany because several pods write into the same dataset at once: every rollout actor
# writes its own shards and the coordinator writes the manifest -- a RayJob's coordinator is its
# driver, on the Ray head; the API server's is the job's own Ray actor (services/jobs.py, 0 CPUs),
# which can land on any Ray node, the head included, not in the API pod. Layout under /data
# (CORRIDOR_HOME):
#   /data/datasets/NAME   corridor rollout --out
#   /data/runs/NAME       corridor train --out (a RayJob's run; then `corridor models import`)
#   /data/models/NAME     the server's models: its trainings, and runs imported with
#                         `corridor models import /data/runs/NAME --name NAME --home /data`
#   /data/corridor.db     the API server's SQLite database (one writer: the single API replica)
#
# EDIT: storageClassName -- a class that supports ReadWriteMany (NFS, CephFS, the EFS CSI driver,
# Filestore, Azure Files). Left out, the cluster's default class is used; most defaults are
# ReadWriteOnce block storage and the claim stays Pending.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: corridor-data
  labels:
    app.kubernetes.io/name: corridor
    app.kubernetes.io/component: storage
spec:
  accessModes:
    - ReadWriteMany
  # storageClassName: efs-sc
  resources:
    requests:
      storage: 200Gi
