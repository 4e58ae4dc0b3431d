# The world service of a training swarm: the dense testbed's train split (the flying swarm's
# world, k8s/fly/world.yaml, flies the eval split). Swarm `train`, apart from the flying one.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dorl-world-train
  labels: { app: dorl-world-train }
spec:
  replicas: 1
  selector:
    matchLabels: { app: dorl-world-train }
  template:
    metadata:
      labels: { app: dorl-world-train }
    spec:
      containers:
        - name: world
          image: dorl-runtime:latest
          args: ["world", "--swarm", "train", "--connect", "tcp/dorl-router:7447", "--testbed", "dense",
                 "--split", "train", "--set", "drones=16"]
          envFrom:
            - secretRef: { name: dorl-swarm-credentials }
          resources:
            requests: { cpu: 250m, memory: 192Mi }
            limits: { memory: 384Mi }
