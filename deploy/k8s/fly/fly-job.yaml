# One-off: wait for the 16 drones and the world, fly 3 episodes (seeds 0-2), print the metrics of
# `dorl evaluate` and the communication by kind as JSON. Episode numbers come from the wall clock,
# above every earlier job's, so the job can be run again (delete it first). A few retries: the
# router may come up after the job's pod.
apiVersion: batch/v1
kind: Job
metadata:
  name: dorl-swarm-fly
spec:
  backoffLimit: 3
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: trigger
          image: dorl-runtime:latest
          args: ["swarm", "fly", "--connect", "tcp/dorl-router:7447", "--swarm", "drones",
                 "--agents", "16", "--seeds", "3", "--ready-timeout", "600", "--json"]
          envFrom:
            - secretRef: { name: dorl-swarm-credentials }
