# The world service of a simulated swarm: the true traffic of the dense testbed, each drone's
# sensor readings, the ground truth. One replica; a restarted world starts a new incarnation and
# takes the next episode a trigger commands. A real swarm has no world service.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dorl-world
  labels: { app: dorl-world }
spec:
  replicas: 1
  selector:
    matchLabels: { app: dorl-world }
  template:
    metadata:
      labels: { app: dorl-world }
    spec:
      containers:
        - name: world
          image: dorl-runtime:latest
          args: ["world", "--swarm", "drones", "--connect", "tcp/dorl-router:7447", "--testbed", "dense",
                 "--set", "drones=16"]
          envFrom:
            - secretRef: { name: dorl-swarm-credentials }
          resources:
            requests: { cpu: 250m, memory: 192Mi }
            limits: { memory: 384Mi }
