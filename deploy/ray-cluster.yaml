# A Ray cluster on AWS EC2 for corridor, for the Ray cluster launcher:
#   ray up deploy/ray-cluster.yaml        (run from the repository root: file_mounts are relative)
#   ray down deploy/ray-cluster.yaml
# Every node runs the image built from deploy/Dockerfile (docker.image below); Ray runs inside
# that container. Datasets and models go to /data, an NFS file system (EFS) mounted on every
# node and passed into the container.
#
# What to edit (marked EDIT below): docker.image (and the GPU worker_image), provider.region /
# availability_zone, the EFS file system in initialization_commands, instance types, worker
# counts. The head's autoscaler starts EC2 instances with boto3, so build the image with
#   --build-arg EXTRA_PACKAGES=boto3
# (nothing is pip-installed when a node starts). The machine running `ray up` needs
# `pip install "ray[default]==2.61.0" boto3` (the image's Ray) and AWS credentials.

cluster_name: corridor

# Upper bound on worker nodes over all worker types.
max_workers: 9
upscaling_speed: 1.0
idle_timeout_minutes: 10

docker:
  # EDIT: the image from deploy/Dockerfile, pushed to a registry every node can pull from.
  image: registry.example.com/corridor:cpu
  container_name: corridor_ray
  pull_before_run: true
  run_options:
    # The launcher copies its bootstrap config and SSH key into the container with `docker cp`
    # (files owned by root, mode 0600): the head's autoscaler must read them, so on launcher
    # nodes the container runs as root. (The Kubernetes manifests run the image as uid 10001.)
    - --user=root
    - --ulimit nofile=65536:65536
    # The shared file system mounted on the host by initialization_commands.
    - -v /data:/data

provider:
  type: aws
  # EDIT: region and zones (EFS mount targets must exist in these zones).
  region: us-west-2
  availability_zone: us-west-2a,us-west-2b
  cache_stopped_nodes: false

auth:
  # The user of the AMI: Ray's default AMIs (AWS Deep Learning AMIs, Docker and the NVIDIA
  # container toolkit included) log in as ubuntu. EDIT if you set ImageId below.
  ssh_user: ubuntu

available_node_types:
  ray.head.default:
    # No rollout actors on the head: it runs GCS, the dashboard/job server, the Ray client
    # server (10001) and the drivers (`ray job submit` entrypoints).
    resources: {"CPU": 0}
    node_config:
      # EDIT: instance type; ImageId: <an AMI with Docker> to replace Ray's default AMI.
      InstanceType: m5.xlarge
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs:
            VolumeSize: 100
            VolumeType: gp3
  ray.worker.cpu:
    # Rollout actors: one CPU each (c5.2xlarge: 8 vCPUs -> 8 actors per node).
    min_workers: 1
    max_workers: 8
    resources: {}
    node_config:
      InstanceType: c5.2xlarge
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs:
            VolumeSize: 100
            VolumeType: gp3
  ray.worker.gpu:
    # Decision Transformer training: `ray job submit --entrypoint-num-gpus 1 -- corridor train ...`
    # starts on this node type (the autoscaler launches one when such a job waits).
    min_workers: 0
    max_workers: 1
    resources: {}
    node_config:
      InstanceType: g5.2xlarge
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs:
            VolumeSize: 150
            VolumeType: gp3
    docker:
      # EDIT: deploy/Dockerfile built with CUDA torch wheels on the default base
      # (--build-arg TORCH_INDEX_URL=https://download.pytorch.org/whl/cu128): same Python and Ray
      # as the CPU image, which one Ray cluster requires.
      worker_image: registry.example.com/corridor:cuda

head_node_type: ray.head.default

# Local path -> path on every node (inside the container). Optional: policies exported after
# the image was built (`corridor appo export`); the committed expert is already in the image.
# Use them with `corridor rollout --registry ~/policies` (on the driver node).
file_mounts:
  "~/policies": "./models/policies"
file_mounts_sync_continuously: false
rsync_exclude:
  - "**/__pycache__"

# On the host, before the container starts.
initialization_commands:
  - sudo mkdir -p /data
  # EDIT: your EFS file system id and region (its security group must allow NFS, port 2049, from
  # the cluster's nodes). Any NFS export that every node can reach works the same way.
  - >-
    mountpoint -q /data || sudo mount -t nfs4
    -o nfsvers=4.1,rsize=1048576,wsize=1048576,hard,timeo=600,retrans=2,noresvport
    fs-0123456789abcdef0.efs.us-west-2.amazonaws.com:/ /data

# Inside the container, on every node: the image already holds everything; check that it does.
setup_commands:
  - corridor --help > /dev/null
  - python -c "import ray, torch, vizdoom"

head_setup_commands:
  - mkdir -p /data/datasets /data/models
  - python -c "import boto3" || (echo "build the image with --build-arg EXTRA_PACKAGES=boto3" && false)

worker_setup_commands: []

# Object store capped as in the embedded ray.init (256 MiB); Ray's default is 30% of the RAM.
head_start_ray_commands:
  - ray stop
  - >-
    ulimit -n 65536; ray start --head --port=6379 --object-store-memory=268435456
    --autoscaling-config=~/ray_bootstrap_config.yaml

worker_start_ray_commands:
  - ray stop
  - ulimit -n 65536; ray start --address=$RAY_HEAD_IP:6379 --object-store-memory=268435456
