# Flying drones as a StatefulSet: pod dorl-drone-<i> is drone <i> (`--id auto` reads the ordinal
# from the host name), so a rescheduled drone comes back with the same id and random streams.
# replicas, `drones=16` here and in world.yaml, and the job's --agents change together.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: dorl-drone
spec:
  serviceName: dorl-drone
  replicas: 16
  podManagementPolicy: Parallel  # drones self-organise; no start order is needed
  selector:
    matchLabels: { app: dorl-drone }
  template:
    metadata:
      labels: { app: dorl-drone }
    spec:
      containers:
        - name: drone
          image: dorl-runtime:latest
          # The lean agent entry point; the shipped policy is package data inside the image.
          command: ["python", "-m", "dorl_runtime.agent"]
          args: ["--id", "auto", "--connect", "tcp/dorl-router:7447", "--swarm", "drones",
                 "--method", "do-rl",
                 "--policy", "/opt/dorl/lib/python3.11/site-packages/dorl_runtime/methods/checkpoints/do-rl.npz",
                 "--set", "drones=16"]
          envFrom:
            - secretRef: { name: dorl-swarm-credentials }
          resources:
            requests: { cpu: 100m, memory: 96Mi }
            limits: { memory: 192Mi }
---
# Headless service: stable DNS names for the StatefulSet's pods.
apiVersion: v1
kind: Service
metadata:
  name: dorl-drone
spec:
  clusterIP: None
  selector: { app: dorl-drone }
