# Shared storage for datasets and models, mounted at /data in every Ray pod and in the API pod.
#
# ReadWriteMany because several pods write into the same dataset at once: every rollout actor
# writes its own shards and the coordinator (RayJob driver on the Ray head, or the API server
# through the Ray client) writes the manifest. Layout under /data (CORRIDOR_HOME):
#   /data/datasets/NAME   corridor rollout --out
#   /data/models/NAME     corridor train --out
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
