# The API server's bearer tokens (CORRIDOR_TOKENS in deploy/k8s/api.yaml reads key "tokens").
# An EXAMPLE, kept out of deploy/k8s/ itself so that `kubectl apply -f deploy/k8s/` skips it: do not
# apply it with these values. Create the Secret with your own tokens
# (at least 16 characters each), e.g.
#   kubectl create secret generic corridor-api-tokens \
#     --from-literal=tokens="{\"$(openssl rand -hex 24)\": \"write\", \"$(openssl rand -hex 24)\": \"read\"}"
# "write" may submit jobs and schedules; "read" may read and run inference.
# The server refuses a token that starts with "replace-me" (these placeholders) at start-up.
apiVersion: v1
kind: Secret
metadata:
  name: corridor-api-tokens
  labels:
    app.kubernetes.io/name: corridor
    app.kubernetes.io/component: api
type: Opaque
stringData:
  tokens: '{"replace-me-with-a-random-write-token": "write", "replace-me-with-a-random-read-token": "read"}'
