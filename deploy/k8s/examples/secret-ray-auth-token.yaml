# Ray's cluster token: RAY_AUTH_TOKEN, key "token", in every Ray pod (deploy/k8s/raycluster.yaml,
# the own cluster of deploy/k8s/rayjob-training.yaml), in the RayJobs' submitter pods and in the API
# pod (deploy/k8s/api.yaml). Ray 2.61 runs with token authentication: a node, driver, Ray client
# or `ray job submit` without this token is refused, so it is what guards the cluster's ports.
# An EXAMPLE, kept out of deploy/k8s/ itself so that `kubectl apply -f deploy/k8s/` skips it: do not
# apply it with this value. Create the Secret with a random token before the RayCluster, e.g.
#   kubectl create secret generic corridor-ray-auth-token --from-literal=token="$(openssl rand -hex 32)"
# (256 random bits, as Ray's own generator makes them).
apiVersion: v1
kind: Secret
metadata:
  name: corridor-ray-auth-token
  labels:
    app.kubernetes.io/name: corridor
    app.kubernetes.io/component: ray
type: Opaque
stringData:
  token: replace-me-with-a-random-ray-cluster-token
