# One-off: wait for the 16 agents to form the tree, run EPOS, print the report as JSON.
apiVersion: batch/v1
kind: Job
metadata:
  name: dorl-swarm-run
spec:
  backoffLimit: 0
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: trigger
          image: dorl-runtime:latest
          args: ["swarm", "run", "--connect", "tcp/dorl-router:7447", "--swarm", "demo",
                 "--agents", "16", "--runs", "3", "--json"]
          envFrom:
            - secretRef: { name: dorl-swarm-credentials }
