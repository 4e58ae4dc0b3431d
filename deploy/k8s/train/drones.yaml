# Learning drones: each fetches the learner's newest weights at start, flies the newest version
# it holds (sampling its actions) and sends each period's transition to the learner. Pod
# dorl-drone-train-<i> is drone <i>. replicas, `drones=16` here, in world.yaml and learner.yaml,
# and the job's --agents change together.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: dorl-drone-train
spec:
  serviceName: dorl-drone-train
  replicas: 16
  podManagementPolicy: Parallel
  selector:
    matchLabels: { app: dorl-drone-train }
  template:
    metadata:
      labels: { app: dorl-drone-train }
    spec:
      containers:
        - name: drone
          image: dorl-runtime:latest
          command: ["python", "-m", "dorl_runtime.agent"]
          args: ["--id", "auto", "--connect", "tcp/dorl-router:7447", "--swarm", "train",
                 "--method", "do-rl", "--train", "--weights-timeout", "600", "--set", "drones=16"]
          envFrom:
            - secretRef: { name: dorl-swarm-credentials }
          resources:
            requests: { cpu: 100m, memory: 96Mi }
            limits: { memory: 192Mi }
---
apiVersion: v1
kind: Service
metadata:
  name: dorl-drone-train
spec:
  clusterIP: None
  selector: { app: dorl-drone-train }
